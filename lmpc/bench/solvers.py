"""Closed-loop QP solver comparison (prints one JSON object): every backend and IPOPT on the EMPC of scenario B.

Runs :func:`lmpc.studies.solvers.compare_solvers` (``rti`` by default) over the case study and a WHTC excerpt
(``--full``: the whole WHTC), pinned to one core (``--cpu``, default 0), and writes to ``--out`` (default
``out/bench_solvers``): ``solvers.json`` (the printed object), ``solvers.md`` (tables), ``figures/*.png``
(time ECDF and box plots per backend, metric deltas against IPOPT, warm against cold), ``steps/*.parquet``
(per-step records) and ``qpset/`` (every ``--export-every``-th QP as a qpsolvers/qpbenchmark ``.npz`` test set
with reference solutions and a manifest).  ``lmpc bench solvers -- [options]`` and ``lmpc study solvers
[options]`` run the same code.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "run"]


def build_parser(prog: str = "bench solvers") -> argparse.ArgumentParser:
    """Return the argument parser of ``lmpc bench solvers`` (the options of :func:`add_arguments`)."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    return ap


def add_arguments(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--backends", nargs="+", default=None,
                    help="QP backends (default: osqp, clarabel, every installed qpsolvers:<name>, cvxpy); "
                         "IPOPT is always the reference")
    ap.add_argument("--cycles", nargs="+", default=["case-study", "whtc"], help="cycles (default: case-study whtc)")
    ap.add_argument("--t-start", type=float, default=0.0, metavar="S", help="start of the WHTC excerpt [s]")
    ap.add_argument("--duration", type=float, default=300.0, metavar="S", help="length of the WHTC excerpt [s]")
    ap.add_argument("--full", action="store_true", help="the whole WHTC instead of the excerpt")
    ap.add_argument("--scenario", default="B", help="A, B, C, D or a scenario TOML")
    ap.add_argument("--variant", default="rti", choices=["lti", "rti", "sqp"], help="EMPC solution variant")
    ap.add_argument("--tol", default="mid", help="tolerance preset for every solver: low | mid | high (default mid)")
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-start runs")
    ap.add_argument("--plant", default="hierarchical", choices=["hierarchical", "surrogate"],
                    help="closed loop: the hierarchical multi-rate loop (default) or the RNN surrogate")
    ap.add_argument("--out", type=Path, default=Path("out/bench_solvers"), help="output folder")
    ap.add_argument("--export-every", type=int, default=10, help="export every k-th QP (0: no export)")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this core (-1: no pinning)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(a: argparse.Namespace) -> dict[str, Any]:
    """Run the comparison from parsed arguments, write the outputs; returns the JSON object."""
    from ..io import pinned_to_core
    from ..studies.solvers import compare_solvers, write_outputs

    t0 = time.perf_counter()
    with pinned_to_core(a.cpu):
        cmp = compare_solvers(a.backends, cycles=a.cycles, whtc_window=None if a.full else (a.t_start, a.t_start + a.duration),
                              scenario=a.scenario, variant=a.variant, tol=a.tol, warm_cold=not a.no_cold,
                              plant=a.plant, export_dir=(a.out / "qpset") if a.export_every > 0 else None,
                              export_every=max(1, a.export_every), cpu=a.cpu if a.cpu >= 0 else None,
                              progress=not a.no_progress, save_steps=a.out / "steps")
    out = cmp.to_json()
    out["wall_s"] = time.perf_counter() - t0
    out["full"] = bool(a.full)
    write_outputs(cmp, a.out, figures=not a.no_figures, payload=out)
    return out


def main(argv: list[str] | None = None) -> int:
    """``python bench/solvers.py [--plant surrogate] [--backends ...] [--full] [--out DIR]``."""
    a = build_parser().parse_args(argv)
    from ..io import stdout_to_stderr

    with stdout_to_stderr():  # solvers may print banners from C: keep stdout for the JSON only
        out = run(a)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
