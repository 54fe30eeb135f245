"""``lmpc diagnose [--quick] [--models DIR] [--json] [--out FILE]``: the fidelity checks with their goals."""

from __future__ import annotations

import json
import sys


def register(sub) -> None:
    """Add ``lmpc diagnose`` (the bring-your-own-engine checks) to the subparsers ``sub``."""
    p = sub.add_parser(
        "diagnose",
        help="the checks for bringing your own engine: airpath steps, FNN/RNN sign tests, soot per lambda band",
        description="Runs the airpath set-point step table, the FNN/EM-1 sign agreement on an off-map actuator "
        "grid, the FNN/EM-1 soot comparison per lambda_O band and the fuel-response sign along the baseline "
        "closed loop, and the RNN sign test, each with its pass/fail against the goals (lmpc.studies.diagnose). "
        "Exit code 1 when a check fails.")
    p.add_argument("--quick", action="store_true", help="reduced checks (a smoke run of a few minutes)")
    p.add_argument("--models", metavar="DIR", help="folder with fnn/ and rnn/ (default: the shipped models)")
    p.add_argument("--cycle", default="whtc", help="cycle of the closed-loop checks")
    p.add_argument("--json", action="store_true", help="print only the JSON result on stdout")
    p.add_argument("--out", metavar="FILE.json", help="also write the JSON result to this file (atomically)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..studies.diagnose import diagnose, format_diagnosis

    res = diagnose(models=args.models, cycle=args.cycle, quick=args.quick, progress=not args.no_progress,
                   log=lambda msg: print(f"lmpc diagnose: {msg}", file=sys.stderr))
    text = json.dumps(res, indent=1, default=float)
    if args.out:
        from ..io import write_text_atomic

        write_text_atomic(args.out, text)
    print(text if args.json else format_diagnosis(res))
    return 0 if res["pass"] else 1
