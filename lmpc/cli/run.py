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
    p.set_defaults(func=_run)


def _run(args) -> int:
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
