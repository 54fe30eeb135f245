"""``lmpc reproduce``: baseline and EMPC-A..D over the case study, the WHTC (and the FTP), Tables I-IV, report."""

from __future__ import annotations


def register(sub) -> None:
    """Add ``lmpc reproduce`` (baseline and EMPC-A..D over the cycles, the paper's tables) to the subparsers ``sub``."""
    p = sub.add_parser("reproduce", help="the main job: baseline and EMPC-A..D over the case study, the WHTC (and the FTP); "
                       "the paper's Tables I-IV beside ours, figures, report.md, Parquet runs")
    p.add_argument("--case", default=None, metavar="CASE",
                   help="case file (or shipped case) setting the plant, airpath MPC, EMPC variant/backend and cycle "
                        "excerpt; the options below override it")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: the case's, else out/reproduce)")
    p.add_argument("--quick", action="store_true", help="short version (a few minutes): case study + a short WHTC excerpt")
    p.add_argument("--variant", default=None, choices=["lti", "rti", "sqp", "ipopt"],
                   help="EMPC solution variant (default: rti)")
    p.add_argument("--solver", default=None, help="QP backend (lmpc.qp.backends names) (default: osqp)")
    p.add_argument("--ftp-file", default=None, metavar="PATH",
                   help="FTP table (default: $LMPC_HOME/cycles/ftp_hd.csv; skipped with a note if missing)")
    p.add_argument("--plant", default=None, choices=["hierarchical", "surrogate"],
                   help="closed loop: the hierarchical loop or the RNN surrogate (EMPC alone) (default: hierarchical)")
    p.add_argument("--emissions", default=None, choices=["fnn", "em1"],
                   help="emission head of the plant: the shipped FNN, as the paper, or EM-1 (default: fnn)")
    p.add_argument("--sensors", nargs="?", const=True, default=None, type=_sensors_value,
                   help="bare: the EMPC measures NOx/soot through sensor dynamics; 'production': the production "
                        "sensor set, read by --estimator (default: the head's values, full state)")
    p.add_argument("--estimator", default=None, choices=["none", "ekf", "mhe"],
                   help="state estimation from the production sensors (implies --sensors production) (default: none)")
    p.add_argument("--cycles", default=None, help="comma-separated subset of case-study,whtc,ftp (default: all; "
                   "with --case: the case's cycle)")
    p.add_argument("--no-calibrate-soot-limit", action="store_true",
                   help="use the soot limit of the scenario files instead of re-deriving it from the WHTC baseline")
    p.add_argument("--resume", action="store_true",
                   help="continue an interrupted study (same options) from its finished runs, kept in the work "
                        "folder .OUT.incomplete next to the output folder; without it a new study starts afresh")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _sensors_value(v: str):
    if v != "production":
        import argparse

        raise argparse.ArgumentTypeError(f"expected 'production' (or no value), got {v!r}")
    return v


def _run(args) -> int:
    import logging

    from ..case import load_case, parse_case, record_study, reproduce_options
    from ..studies.reproduce import reproduce

    case = load_case(args.case) if args.case else parse_case({"cycle": {"name": "whtc"}})
    case = case.with_overrides({"supervisor.variant": args.variant, "supervisor.solver": args.solver,
                                "plant.kind": args.plant, "plant.emissions": args.emissions,
                                "plant.sensors": "production" if args.estimator not in (None, "none")
                                and args.sensors is None else args.sensors,
                                "plant.estimator": args.estimator, "cycle.ftp_file": args.ftp_file,
                                "output.out": args.out}, where=f"{args.case or 'defaults'} + command line")
    opts = reproduce_options(case)
    cycles = args.cycles.split(",") if args.cycles else ([case.cycle.name] if args.case else None)
    out = case.output.out or "out/reproduce"
    notes = []
    if args.case:
        notes.append(f"Case {case.case.name!r}: the study runs the paper's baseline and EMPC-A..D; the case's "
                     "[supervisor] scenario and [supervisor.empc] settings are not used by lmpc reproduce")
    study = reproduce(out, quick=args.quick, cycles=cycles, calibrate_soot_limit=not args.no_calibrate_soot_limit,
                      progress=not args.no_progress, resume=args.resume, print_fn=print, **opts)
    record_study(out, case, notes)
    logging.getLogger("lmpc.cli").info("report: %s", study.report_path)
    return 0
