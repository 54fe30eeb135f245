"""``lmpc run [CASE] [overrides]``: one case -- a case file or a shipped case -- over its cycle.

``lmpc run case.toml`` runs a case file (:mod:`lmpc.case`); ``lmpc run --cycle whtc --scenario B`` the same
without a file.  Every option overrides the case (an option not given leaves the file's value).  Prints a
summary (``--json``: only the JSON object); ``--out DIR`` saves the run with ``case.toml`` (the resolved
case), ``report.md`` and the manifests (each with the assumptions behind the plant and data).
"""

from __future__ import annotations

import json
import logging

log = logging.getLogger("lmpc.cli")

#: option dest -> case key (the options are overrides of the case file)
OVERRIDES = {"cycle": "cycle.name", "t_start": "cycle.t_start", "duration": "cycle.duration",
             "ftp_file": "cycle.ftp_file", "plant": "plant.kind", "emissions": "plant.emissions",
             "sensors": "plant.sensors", "estimator": "plant.estimator", "airpath_variant": "airpath.variant", "airpath_solver": "airpath.solver",
             "horizon": "airpath.horizon", "scenario": "supervisor.scenario", "variant": "supervisor.variant",
             "solver": "supervisor.solver", "preview": "supervisor.preview", "soot_limit": "supervisor.soot_limit_pct",
             "out": "output.out"}


def add_case_options(p) -> None:
    """Add the case-override options shared by ``lmpc run`` to the parser ``p`` (defaults: :mod:`lmpc.case`)."""
    p.add_argument("case", nargs="?", default=None, metavar="CASE",
                   help="case file (TOML, lmpc.case) or a shipped case (A, B, C, D, baseline); options override it")
    g = p.add_argument_group("case overrides (default: the case file's value, else lmpc.case's default)")
    g.add_argument("--cycle", help="cycle: whtc, case-study, ftp, seeded-SEED or a CSV path (default: whtc)")
    g.add_argument("--t-start", type=float, metavar="S", help="start of the excerpt [s] (default: cycle start)")
    g.add_argument("--duration", type=float, metavar="S", help="length of the excerpt [s] (default: to the cycle end)")
    g.add_argument("--ftp-file", metavar="PATH", help="the FTP table for --cycle ftp (default: $LMPC_HOME/cycles/ftp_hd.csv)")
    g.add_argument("--scenario", help="A, B, C, D, baseline or a scenario TOML (default: B)")
    g.add_argument("--variant", choices=["lti", "rti", "sqp", "ipopt"], help="EMPC variant (default: the scenario's)")
    g.add_argument("--solver", help="QP backend of the EMPC (default: the scenario's)")
    g.add_argument("--plant", choices=["hierarchical", "surrogate"], help="closed loop (default: hierarchical)")
    g.add_argument("--emissions", choices=["fnn", "em1"], help="plant emission head (default: fnn)")
    g.add_argument("--sensors", nargs="?", const=True, type=_sensors_value,
                   help="bare: the EMPC measures NOx/soot through sensor dynamics; 'production': the production "
                        "sensor set, read by --estimator (default: off)")
    g.add_argument("--estimator", choices=["none", "ekf", "mhe"],
                   help="state estimation from the production sensors (implies --sensors production) (default: none)")
    g.add_argument("--preview", action="store_const", const=True, help="preview N_e and w_trg from the cycle (default: off)")
    g.add_argument("--soot-limit", type=float, metavar="PCT", help="Soot^lim [%%] (default: the scenario's)")
    g.add_argument("--airpath-variant", choices=["qp", "ipopt"], help="airpath MPC variant (default: qp)")
    g.add_argument("--airpath-solver", help="QP backend of the airpath MPC (default: osqp)")
    g.add_argument("--horizon", type=int, metavar="N", help="airpath MPC horizon (20 ms steps) (default: 10)")
    g.add_argument("--out", metavar="DIR", help="save the run (Parquet, manifests, case.toml, report.md) here")


def _sensors_value(v: str):
    if v != "production":
        import argparse

        raise argparse.ArgumentTypeError(f"expected 'production' (or no value), got {v!r}")
    return v


def case_from_args(args):
    """Return the case of ``args.case`` (or the defaults) with the given options as overrides."""
    from ..case import load_case, parse_case

    case = load_case(args.case) if args.case else parse_case({})
    if getattr(args, "estimator", None) not in (None, "none") and getattr(args, "sensors", None) is None:
        args.sensors = "production"
    return case.with_overrides({key: getattr(args, dest, None) for dest, key in OVERRIDES.items()},
                               where=f"{args.case}, with the command-line options" if args.case else "command line")


def register(sub) -> None:
    """Add ``lmpc run`` (one case over its cycle) to the subparsers ``sub``."""
    p = sub.add_parser("run", help="run one case (case file or options) over its cycle and print its metrics")
    add_case_options(p)
    p.add_argument("--json", action="store_true", help="print only the JSON summary on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--realtime", action="store_true",
                   help="pace the run to the wall clock on 2 cores (EMPC in its own process; see 'lmpc realtime')")
    p.add_argument("--speedup", type=float, default=1.0, help="with --realtime: simulated seconds per wall second")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..case import run_case_file, run_summary, save_run

    case = case_from_args(args)
    if args.realtime:
        return _run_realtime(args, case)
    run = run_case_file(case, progress=not args.no_progress)
    summary = run_summary(run)
    if case.output.out:
        summary["out"] = str(save_run(run, case, case.output.out))
        log.info("saved: %s", summary["out"])
    if args.json:
        print(json.dumps(summary, indent=2, default=float))
    else:
        _print_summary(summary)
    return 0


def _print_summary(summary) -> None:
    import pandas as pd

    print(f"{summary['scenario']} over {summary['cycle']} ({summary['wall_s']:.1f} s wall)")
    if summary["metrics"]:
        m = summary["metrics"]
        print(pd.DataFrame({"metric": list(m), "value": list(m.values())}).to_markdown(index=False, floatfmt=".6g"))
    if summary["stats"]:
        st = pd.DataFrame(summary["stats"]).T
        st = st[[c for c in st.columns if not isinstance(st[c].iloc[0], dict)]]   # scalars only; --json has all
        print(st.to_markdown(floatfmt=".4g"))


def _run_realtime(args, case) -> int:
    """``lmpc run --realtime``: the same case through :func:`lmpc.sim.realtime.run_realtime`."""
    import argparse

    from ..errors import ConfigurationError
    from . import realtime

    sup = case.supervisor
    if case.plant.kind != "hierarchical" or case.plant.sensors or sup.preview or sup.soot_limit_pct is not None \
            or sup.empc or case.airpath.weights is not None:
        raise ConfigurationError("--realtime runs the hierarchical plant with the scenario's settings; drop "
                                 "--plant surrogate, --sensors, --preview, --soot-limit, [supervisor.empc] and "
                                 "[airpath.weights]")
    rt_args = argparse.Namespace(
        cycle=case.cycle.name, scenario=sup.scenario, variant=sup.variant or "rti", solver=sup.solver or "osqp",
        airpath_variant=case.airpath.variant, emissions=case.plant.emissions, speedup=args.speedup,
        t_start=case.cycle.t_start, duration=case.cycle.duration, budget_fraction=None,
        cores="0,1", priority=None, search=False, max_speedup=64.0, out=case.output.out,
        no_progress=args.no_progress, json=args.json)
    return realtime._run(rt_args)
