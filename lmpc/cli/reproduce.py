"""``lmpc reproduce``: baseline and EMPC-A..D over the case study, the WHTC (and the FTP), Tables I-IV, report."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("reproduce", help="reproduce the paper's Tables I-IV, figures and report (out/reproduce/)")
    p.add_argument("--out", default="out/reproduce", help="output folder (default: out/reproduce)")
    p.add_argument("--quick", action="store_true", help="short version (about a minute): case study + a short WHTC excerpt")
    p.add_argument("--variant", default="rti", choices=["lti", "rti", "sqp", "ipopt"], help="EMPC solution variant")
    p.add_argument("--solver", default="osqp", help="QP backend (lmpc.qp.backends names; default osqp)")
    p.add_argument("--ftp", default=None, help="FTP table (default $LMPC_HOME/cycles/ftp_hd.csv; skipped with a note if missing)")
    p.add_argument("--plant", default="hierarchical", choices=["hierarchical", "surrogate"],
                   help="closed loop: the hierarchical loop (default) or the RNN surrogate (EMPC alone)")
    p.add_argument("--emissions", default="fnn", choices=["fnn", "em1"],
                   help="emission head of the plant (default: the shipped FNN, as the paper; em1: EM-1)")
    p.add_argument("--sensors", action="store_true",
                   help="the EMPC measures NOx/soot through sensor dynamics (default: the head's values)")
    p.add_argument("--cycles", default=None, help="comma-separated subset of case-study,whtc,ftp")
    p.add_argument("--no-calibrate-soot-limit", action="store_true",
                   help="use the soot limit of the scenario files instead of re-deriving it from the WHTC baseline")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..studies.reproduce import reproduce

    study = reproduce(args.out, quick=args.quick, variant=args.variant, solver=args.solver, ftp_path=args.ftp,
                      plant=args.plant, cycles=args.cycles.split(",") if args.cycles else None,
                      calibrate_soot_limit=not args.no_calibrate_soot_limit, progress=not args.no_progress,
                      emission_head=args.emissions, sensors=args.sensors)
    print(f"\nreport: {study.report_path}")
    return 0
