"""``lmpc plant validate`` and ``lmpc plant steady``: thin wrappers over :mod:`lmpc.engine`."""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc plant validate|steady`` to the subparsers ``sub``."""
    p = sub.add_parser("plant", help="the engine plant: validation table, steady states")
    ps = p.add_subparsers(dest="plant_command", metavar="ACTION")
    v = ps.add_parser("validate", help="check the plant against the targets of spec section 5")
    v.add_argument("--json", action="store_true", help="print the table as JSON")
    v.add_argument("--group", action="append", help="only these groups (equations, steady, internals, "
                   "steps, dc_map); repeatable")
    v.set_defaults(func=_validate)
    s = ps.add_parser("steady", help="steady state for constant inputs")
    s.add_argument("--speed", type=float, required=True, help="engine speed [rpm]")
    s.add_argument("--fuel", type=float, required=True, help="injected fuel [mg/stroke = mg per cylinder and cycle]")
    s.add_argument("--egr", type=float, required=True, help="EGR valve command [%%]")
    s.add_argument("--vgt", type=float, required=True, help="VGT command [%%], 100 = open")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.set_defaults(func=_steady)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _validate(args) -> int:
    from ..engine.validation import format_table, validate

    rows = validate(args.group)
    ok = all(r.passed for r in rows)
    if args.json:
        print(json.dumps({"passed": ok, "n_checks": len(rows), "n_failed": sum(not r.passed for r in rows),
                          "checks": [r.to_dict() for r in rows]}, indent=1))
    else:
        print(format_table(rows))
    return 0 if ok else 1


def _steady(args) -> int:
    from ..engine.model import OUTPUT_UNITS, STATE_NAMES
    from ..engine.steady import steady_state

    _check_ranges(args)
    ss = steady_state(args.speed, args.fuel, args.egr, args.vgt)
    if args.json:
        print(json.dumps({"inputs": {"n_e": ss.n_e, "u_delta": ss.u_delta, "u_egr": ss.u_egr,
                                     "u_vgt": ss.u_vgt},
                          "x": dict(zip(STATE_NAMES, ss.x.tolist())), "outputs": ss.outputs,
                          "residual": ss.residual, "converged": ss.converged}, indent=1))
    else:
        print(f"steady state at n_e={ss.n_e:g} rpm, u_delta={ss.u_delta:g} mg, u_egr={ss.u_egr:g} %, "
              f"u_vgt={ss.u_vgt:g} % (scaled residual {ss.residual:.2e})")
        for k, v in ss.outputs.items():
            print(f"  {k:<12} {v:14.6g} {OUTPUT_UNITS.get(k, '')}")
    return 0


def _check_ranges(args) -> None:
    """Check the plant's input ranges: a value outside is an error naming the option (the model would clamp it)."""
    import math

    from ..cycles import PLANT_N_MAX, PLANT_N_MIN
    from ..errors import ConfigurationError

    for opt, v, lo, hi, unit in (("--speed", args.speed, PLANT_N_MIN, PLANT_N_MAX, "rpm"),
                                 ("--fuel", args.fuel, 0.0, 250.0, "mg/stroke"),
                                 ("--egr", args.egr, 0.0, 100.0, "%"), ("--vgt", args.vgt, 20.0, 100.0, "%")):
        if not (math.isfinite(v) and lo <= v <= hi):
            raise ConfigurationError(f"{opt}: expected {lo:g}-{hi:g} {unit} (the plant's range), got {v:g}")
