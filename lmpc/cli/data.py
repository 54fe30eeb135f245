"""``lmpc data generate``: the generated dynamometer data sets (thin wrapper over :mod:`lmpc.data.generate`)."""

from __future__ import annotations

import json


def register(sub) -> None:
    """Add ``lmpc data generate`` (dynamometer data sets from the plant) to the subparsers ``sub``."""
    p = sub.add_parser("data", help="dynamometer data sets: generation from the plant")
    ps = p.add_subparsers(dest="data_command", metavar="ACTION")
    g = ps.add_parser("generate", help="generate the steady-state (3000 points, EGR/VGT swept) and transient (36001 samples) "
                      "sets, merge them (paper rule) and draw the soot histogram")
    g.add_argument("--out", default="dyno-data", help="output folder (default: ./dyno-data)")
    g.add_argument("--seed", type=int, default=0, help="random seed (same seed -> identical data)")
    g.add_argument("--tiny", action="store_true", help="small sets for a quick check (30 points, 60 s)")
    g.add_argument("--csv", action="store_true", help="also write CSV copies next to the Parquet files")
    g.add_argument("--no-figure", action="store_true", help="skip the soot histogram")
    g.add_argument("--json", action="store_true", help="print the manifest summary as JSON")
    g.set_defaults(func=_generate)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def _generate(args) -> int:
    from ..data.generate import DynoConfig, generate_dyno

    cfg = DynoConfig.tiny(seed=args.seed) if args.tiny else DynoConfig(seed=args.seed)
    ds = generate_dyno(cfg)
    out = ds.save(args.out, csv=args.csv, figure=not args.no_figure)
    summary = {"out": str(out), "seed": args.seed, "rows": ds.manifest["rows"], "merge": ds.manifest["merge"],
               "files": sorted(p.name for p in out.iterdir() if not p.name.startswith("."))}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        r = summary["rows"]
        m = summary["merge"]
        print(f"wrote {out}: {r['steady']} steady-state points, {r['transient']} transient samples; merged "
              f"{r['merged']} rows ({m['steady_dropped']} steady points above {m['soot_max_steady_pct']} % soot "
              "dropped)")
    return 0
