"""``lmpc study tradeoff|solvers|seeds|fnn-data``: the studies with their outputs (tables, figures, JSON) in ``--out``.

``lmpc study solvers`` is the solver-backend comparison of ``lmpc bench solvers`` (same options and outputs);
``lmpc study tradeoff`` the accuracy-speed trade-off sweep (resumable; ``--executor`` / ``--scheduler``).
``lmpc study seeds`` runs baseline and EMPC-A..D once per trained model set (:mod:`lmpc.studies.seeds`).
``lmpc study fnn-data`` is the FNN's learning curve: the shipped pipeline's data plus the dyno data of further
generator seeds, scored on the same test rows (:func:`lmpc.studies.model_limits.fnn_learning_curve`).
All print a short summary instead of the whole JSON (``--json`` prints the JSON).
"""

from __future__ import annotations

import json
from typing import Any


def register(sub) -> None:
    """Add ``lmpc study solvers|tradeoff|seeds|fnn-data`` to the subparsers ``sub``."""
    p = sub.add_parser("study", help="run a study (solver comparison, accuracy-speed trade-off, model "
                       "sets, FNN data) with its outputs")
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
    _register_seeds(ss)
    _register_fnn_data(ss)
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


def _register_seeds(ss) -> None:
    d = ss.add_parser("seeds", help="baseline and EMPC-A..D (case study, WHTC) once per trained model set (e.g. "
                      "pipeline seeds); the paper's directions per set")
    g = d.add_mutually_exclusive_group(required=True)
    g.add_argument("--models", nargs="+", metavar="DIR",
                   help="model folders with fnn/ and rnn/ (lmpc models train --seed N --out DIR); one study each")
    g.add_argument("--runs", nargs="+", metavar="DIR",
                   help="finished lmpc reproduce / lmpc study seeds folders: build the table only, no simulation")
    d.add_argument("--labels", nargs="+", metavar="LABEL", help="with --runs: one label per folder")
    d.add_argument("--out", default="out/seeds", help="output folder (default: out/seeds): OUT/<label>/ per set "
                   "and OUT/seeds.json")
    d.add_argument("--cycles", default="case-study,whtc",
                   help="comma-separated cycles (default: case-study,whtc; 'seeded-N' adds a held-out trace; the "
                        "soot limit is re-derived from the WHTC baseline, so keep whtc)")
    d.add_argument("--quick", action="store_true", help="the WHTC excerpt of lmpc reproduce --quick")
    d.add_argument("--t-start", type=float, metavar="S", help="start of the WHTC excerpt [s] (default: cycle start)")
    d.add_argument("--duration", type=float, metavar="S",
                   help="length of the WHTC excerpt [s] (default: to the cycle end)")
    d.add_argument("--case-study-duration", type=float, metavar="S",
                   help="run only the first S seconds of the case study (default: all of it)")
    d.add_argument("--variant", default=None, choices=["lti", "rti", "sqp", "ipopt"],
                   help="EMPC solution variant (default: that of lmpc reproduce)")
    d.add_argument("--resume", action="store_true", help="continue each set's interrupted study")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.add_argument("--json", action="store_true", help="print the whole JSON object")
    d.set_defaults(func=_seeds)


def _seeds(args) -> int:
    from ..errors import ConfigurationError
    from ..studies.seeds import collect, format_seeds, run_seeds

    if args.runs:
        if args.labels is not None and len(args.labels) != len(args.runs):
            raise ConfigurationError(f"--labels: expected {len(args.runs)} labels (one per --runs folder), "
                                     f"got {len(args.labels)}")
        res = collect(args.runs, args.out, labels=args.labels)
    else:
        if args.labels is not None:
            raise ConfigurationError("--labels goes with --runs (with --models the label is seed-N from the "
                                     "folder's pipeline.json)")
        kw = {} if args.variant is None else {"variant": args.variant}
        window = None
        if args.t_start is not None or args.duration is not None:
            t0 = float(args.t_start or 0.0)
            window = (t0, t0 + args.duration if args.duration is not None else 1e9)
        cs = None if args.case_study_duration is None else (0.0, float(args.case_study_duration))
        res = run_seeds(args.models, args.out, cycles=[c.strip() for c in args.cycles.split(",") if c.strip()],
                        quick=args.quick, whtc_window=window, case_study_window=cs, resume=args.resume,
                        progress=not args.no_progress, **kw)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(format_seeds(res))
        print(f"outputs: {args.out}/seeds.json")
    return 0


def _register_fnn_data(ss) -> None:
    d = ss.add_parser("fnn-data", help="FNN learning curve: more generated dyno data, the same test rows and "
                      "hyper-parameters; the test MAE against the paper's")
    d.add_argument("--extra-seeds", nargs="+", type=int, default=[1, 2], metavar="SEED",
                   help="generator seeds of the added dyno data sets, one more per point (default: 1 2)")
    d.add_argument("--models", metavar="DIR", help="folder with fnn/ whose chosen momentum and learning rate are "
                   "kept (default: the shipped models)")
    d.add_argument("--no-sign", action="store_true", help="skip the off-map sign agreement of each point's FNN")
    d.add_argument("--tiny", action="store_true", help="tiny data and training (seconds; a smoke run)")
    d.add_argument("--out", default="out/fnn-data", help="output folder (default: out/fnn-data): "
                   "fnn_data.json and fnn_data.png")
    d.add_argument("--no-progress", action="store_true", help="no progress bars")
    d.add_argument("--json", action="store_true", help="print the whole JSON object")
    d.set_defaults(func=_fnn_data)


def _fnn_data(args) -> int:
    from pathlib import Path

    from ..errors import ConfigurationError
    from ..io import write_json_atomic
    from ..nn.artifact import default_model_dir, load_fnn
    from ..studies.model_limits import fnn_learning_curve, plot_learning_curve

    kw: dict[str, Any] = {}
    if args.tiny:
        from ..data.generate import DynoConfig
        from ..training.fnn import FNNTrainConfig

        kw = {"dyno": DynoConfig.tiny(), "fnn_config": FNNTrainConfig.tiny(grid=False)}
    else:
        folder = Path(args.models) / "fnn" if args.models else default_model_dir("fnn")
        if not (folder / "manifest.json").is_file():
            raise ConfigurationError(f"--models {args.models}: no fnn/manifest.json there; expected a folder with "
                                     "fnn/ as written by 'lmpc models train'")
        kw["fnn"] = load_fnn(folder)
    res = fnn_learning_curve(args.extra_seeds, sign=not args.no_sign, progress=not args.no_progress, **kw)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    res["outputs"] = {"json": str(out / "fnn_data.json"), "figure": str(out / "fnn_data.png")}
    write_json_atomic(out / "fnn_data.json", res)
    plot_learning_curve(res, out / "fnn_data.png")
    if args.json:
        print(json.dumps(res, indent=2, default=float))
        return 0
    import pandas as pd

    rows = [{"extra seeds": " ".join(map(str, p["extra_seeds"])) or "-", "train rows": p["train_rows"],
             "epochs": p["epochs"], **{k.replace("fnn_mae_", ""): v for k, v in p["mae"].items()
                                        if k.startswith("fnn_mae_")},
             "test NN dist. transient": p["coverage"].get("transient"), "sign": p.get("sign_agreement")}
            for p in res["points"]]
    rows.append({"extra seeds": "paper", **{k.replace("fnn_mae_", ""): v for k, v in res["paper"].items()}})
    print(pd.DataFrame(rows).to_markdown(index=False, floatfmt=".4g"))
    print("outputs: " + ", ".join(res["outputs"].values()))
    return 0
