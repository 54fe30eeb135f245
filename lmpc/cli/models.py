"""``lmpc models train`` and ``lmpc models report``.

Thin wrappers over :mod:`lmpc.studies.pipeline` and :mod:`lmpc.studies.models_report`.
"""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc models train|report`` to the subparsers ``sub``."""
    p = sub.add_parser("models", help="emission models: train the FNN/RNN pipeline, accuracy report")
    ps = p.add_subparsers(dest="models_command", metavar="ACTION")
    t = ps.add_parser("train", help="data generation -> FNN -> RNN data -> RNN (paper section II)")
    t.add_argument("--stage", choices=("all", "data", "fnn", "rnn"), default="all",
                   help="run the whole pipeline or one stage (default: all)")
    t.add_argument("--data", metavar="FILE", default=None,
                   help="train the FNN on your own dynamometer file (CSV/Parquet in the dyno schema, "
                        "docs/data-format.md) instead of the generated data")
    t.add_argument("--out", default="models-trained",
                   help="output folder (default: ./models-trained; pass the repository's lmpc/resources/models/ to "
                        "replace the shipped models)")
    t.add_argument("--data-dir", default=None, help="where generated data go (default: OUT/data)")
    t.add_argument("--seed", type=int, default=0, help="random seed (same seed -> same data and models)")
    t.add_argument("--steady-points", type=int, default=None, metavar="N",
                   help="steady-state mapping points of the generated dyno data (default: the shipped set's, "
                        "lmpc.data.generate.SteadyConfig.n_points)")
    t.add_argument("--transient-s", type=float, default=None, metavar="S",
                   help="length of the generated transient recording [s] (default: the shipped set's, "
                        "lmpc.data.generate.TransientConfig.duration_s)")
    t.add_argument("--transient-airpath", choices=("pi", "mpc"), default=None,
                   help="airpath controller of the generated transient recording: map feed-forward + PI (pi, "
                        "the shipped set) or the closed loops' airpath MPC on the map set-points (mpc)")
    t.add_argument("--tiny", action="store_true", help="tiny configuration (seconds; for CI)")
    t.add_argument("--no-progress", action="store_true", help="no progress bars")
    t.add_argument("--json", action="store_true", help="print the report as JSON")
    t.set_defaults(func=_train)
    r = ps.add_parser("report", help="accuracy figures recomputed from the model artifacts")
    r.add_argument("--models", default=None, help="models folder (default: the shipped lmpc/resources/models/)")
    r.add_argument("--json", action="store_true", help="print JSON")
    r.add_argument("--no-jacobian", action="store_true", help="skip the RNN Jacobian timing")
    r.add_argument("--repeats", type=int, default=3000, help="repeats of the Jacobian timing")
    r.set_defaults(func=_report)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


_KEYS = ("fnn_mae_nox_ppm_transient", "fnn_mae_nox_ppm_steady", "fnn_mae_soot_pct_transient",
         "fnn_mae_soot_pct_steady", "rnn_vs_fnn_nox_ppm", "rnn_vs_fnn_soot_pct", "rnn_jacobian_us")


def _table(rep: dict) -> str:
    import pandas as pd

    paper = rep.get("paper", {})

    def num(v):
        return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None

    return pd.DataFrame({"figure": list(_KEYS), "lmpc": [num(rep.get(k)) for k in _KEYS],
                         "paper": [num(paper.get(k)) for k in _KEYS]}).to_markdown(index=False, floatfmt=".4g",
                                                                                   missingval="-")


def _train(args) -> int:
    from ..studies.pipeline import PipelineConfig, run_pipeline

    cfg = PipelineConfig.tiny(seed=args.seed) if args.tiny else PipelineConfig.paper(seed=args.seed)
    if args.steady_points is not None or args.transient_s is not None or args.transient_airpath is not None:
        from dataclasses import replace

        from ..errors import ConfigurationError

        if args.data is not None:
            raise ConfigurationError("--steady-points / --transient-s / --transient-airpath shape the generated dyno "
                                     "data; with --data the FNN trains on your file")
        if args.steady_points is not None and args.steady_points < 1:
            raise ConfigurationError(f"--steady-points: expected a positive integer, got {args.steady_points}")
        if args.transient_s is not None and not args.transient_s > 0:
            raise ConfigurationError(f"--transient-s: expected a positive length in seconds, got {args.transient_s}")
        d = cfg.dyno
        steady = d.steady if args.steady_points is None else replace(d.steady, n_points=args.steady_points)
        transient = d.transient if args.transient_s is None else replace(d.transient, duration_s=args.transient_s)
        if args.transient_airpath is not None:
            transient = replace(transient, airpath=args.transient_airpath)
        cfg.dyno = replace(d, steady=steady, transient=transient)
    if args.no_progress:
        cfg.progress = False
    res = run_pipeline(cfg, args.out, stages=args.stage, data_file=args.data, data_dir=args.data_dir)
    if args.json:
        print(json.dumps(res.report or {"timings_s": res.timings_s}, indent=1, default=str))
    else:
        print(f"wrote {res.out} (stages: {args.stage}; {res.timings_s.get('total_s', 0.0):.1f} s)")
        if res.report:
            print(_table(res.report))
    return 0


def _report(args) -> int:
    from ..studies.models_report import compute_report

    rep = compute_report(args.models, jacobian=not args.no_jacobian, repeats=args.repeats)
    if args.json:
        print(json.dumps(rep, indent=1, default=str))
    else:
        print(_table(rep))
    return 0
