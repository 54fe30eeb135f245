"""``lmpc study tradeoff|solvers``: the studies with their outputs (tables, figures, JSON) in ``--out``.

``lmpc study solvers`` is the solver-backend comparison of ``lmpc bench solvers`` (same options and outputs);
``lmpc study tradeoff`` the accuracy-speed trade-off sweep (resumable; ``--executor`` / ``--scheduler``).
Both print a short summary instead of the whole JSON (``--json`` prints the JSON).
"""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc study solvers|tradeoff|seeds`` to the subparsers ``sub``."""
    p = sub.add_parser("study", help="run a study (solver comparison, accuracy-speed trade-off) with its outputs")
    ss = p.add_subparsers(dest="study", metavar="STUDY")
    from ..bench import solvers as bench_solvers
    from ..bench import tradeoff as bench_tradeoff

    s = ss.add_parser("solvers", help="closed-loop QP solver comparison against IPOPT (= lmpc bench solvers)")
    bench_solvers.add_arguments(s)
    s.add_argument("--json", action="store_true", help="print the whole JSON object")
    s.set_defaults(func=_solvers)
    t = ss.add_parser("tradeoff", help="accuracy-speed trade-off sweep with its Pareto front")
    bench_tradeoff.add_arguments(t)
    t.add_argument("--json", action="store_true", help="print the whole JSON object")
    t.set_defaults(func=_tradeoff)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1] if not getattr(a, "study", None) else 0)


def _run_study(args, run, summary) -> int:
    """Run a study, then print its whole JSON (``--json``) or ``summary(out)`` and the output paths."""
    out = run(args)
    if args.json:
        print(json.dumps(out, indent=2, default=float))
        return 0
    summary(out)
    print("outputs: " + ", ".join(out["outputs"].values()))
    return 0


def _solvers(args) -> int:
    from ..bench.solvers import run

    return _run_study(args, run, _print_solvers)


def _print_solvers(out) -> None:
    import pandas as pd

    rows = [{"backend": r["backend"], "start": "warm" if r["warm_start"] else "cold", "cycle": r["cycle"],
             "step p50 [ms]": r.get("step_ms_p50"), "step p99 [ms]": r.get("step_ms_p99"),
             "failures": r.get("failures"),
             "dNOx vs IPOPT [%]": (r.get("metric_delta_vs_ipopt_pct") or {}).get("cum_nox_g"),
             "error": r.get("error", "")} for r in out["results"]]
    print(pd.DataFrame(rows).to_markdown(index=False, floatfmt=".4g"))


def _tradeoff(args) -> int:
    from ..bench.tradeoff import run

    return _run_study(args, run, _print_tradeoff)


def _print_tradeoff(out) -> None:
    print(f"{out['n_cells']} cells: {out['computed']} computed, {out['skipped']} already done, "
          f"{len(out['failed'])} failed")
    import pandas as pd

    front = sorted((r for r in out["results"] if r.get("pareto")), key=lambda r: r["step_ms_p50"])
    print("Pareto front:")
    print(pd.DataFrame({"cell": [r["label"] for r in front], "step p50 [ms]": [r["step_ms_p50"] for r in front],
                        "closed-loop cost": [r["closed_loop_cost"] for r in front]})
          .to_markdown(index=False, floatfmt=".4f"))
