"""``lmpc case schema|show``: the case-file format (:mod:`lmpc.case`)."""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc case schema|show`` to the subparsers ``sub``."""
    p = sub.add_parser("case", help="case files: print the JSON Schema, show a resolved case")
    cs = p.add_subparsers(dest="case_command", metavar="ACTION")
    s = cs.add_parser("schema", help="print the JSON Schema of a case file (for editors)")
    s.set_defaults(func=_schema)
    w = cs.add_parser("show", help="print a case file resolved (every default filled in) and its assumptions")
    w.add_argument("case", metavar="CASE", help="case file (TOML) or a shipped case (A, B, C, D, baseline)")
    w.add_argument("--json", action="store_true", help="print only JSON (the resolved case and the assumptions)")
    w.set_defaults(func=_show)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _schema(args) -> int:
    from ..case import json_schema

    print(json.dumps(json_schema(), indent=2))
    return 0


def _show(args) -> int:
    from ..case import assumptions, load_case, to_toml

    case = load_case(args.case)
    if args.json:
        print(json.dumps({"case": case.resolved(), "assumptions": assumptions(case)}, indent=2))
    else:
        print(to_toml(case.resolved()), end="")
        print("\n# assumptions:\n" + "\n".join(f"#  - {a}" for a in assumptions(case)))
    return 0
