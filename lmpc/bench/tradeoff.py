"""Accuracy-speed trade-off sweep of the EMPC (prints one JSON object): compute per step against closed-loop cost.

Runs :func:`lmpc.studies.tradeoff.run_tradeoff` -- variant (lti, rti, sqp with k QPs, ipopt) x horizon (5, 10,
20, 40) x tolerance preset x warm start x sparse/condensed x backend, the default subset or ``--full`` -- as a
resumable sweep (:mod:`lmpc.studies.sweep` on an executor of :mod:`lmpc.studies.executors`; process pool by
default, ``--executor``, ``--scheduler tcp://HOST:PORT`` or ``--scheduler local`` / ``--executor dask:local`` for Dask) and writes to ``--out`` (default
``out/tradeoff``): ``sweep/`` (one record per cell), ``tradeoff.json`` (the printed object: one row per cell
with ``variant``, ``horizon``, ``step_ms_p50``, ``closed_loop_cost``, ..., ``pareto``), ``tradeoff.md``
(Pareto front and all cells) and ``pareto.png``.  ``lmpc study tradeoff [options]`` runs the same code.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

__all__ = ["main", "build_parser", "add_arguments", "run"]


def _bool(s: str) -> bool:
    v = s.strip().lower()
    if v in ("1", "true", "on", "yes", "warm"):
        return True
    if v in ("0", "false", "off", "no", "cold"):
        return False
    raise argparse.ArgumentTypeError(f"expected on/off, got {s!r}")


def add_arguments(ap: argparse.ArgumentParser) -> None:
    """Add the trade-off study's options (grid axes, tolerances, executor) to the parser ``ap``."""
    from ..studies.executors import add_executor_arguments

    ap.add_argument("--full", action="store_true", help="the whole product grid (long: meant for a cluster)")
    ap.add_argument("--variants", nargs="+", default=None, choices=["lti", "rti", "sqp", "ipopt"],
                    help="EMPC variants of the grid (default: the study's grid)")
    ap.add_argument("--horizons", nargs="+", type=int, default=None, help="horizons N of the grid (default: the study's grid)")
    ap.add_argument("--tols", nargs="+", default=None, choices=["low", "mid", "high"],
                    help="solver tolerance presets of the grid (default: the study's grid)")
    ap.add_argument("--warm", nargs="+", type=_bool, default=None, help="on/off values of the warm-start axis")
    ap.add_argument("--forms", nargs="+", default=None, choices=["sparse", "condensed"],
                    help="QP transcriptions of the grid (default: the study's grid)")
    ap.add_argument("--backends", nargs="+", default=None, help="QP backends of the grid (default: the study's grid)")
    ap.add_argument("--sqp-iters", nargs="+", type=int, default=None, help="k of the sqp variant")
    ap.add_argument("--scenario", default="B", help="A, B, C, D or a scenario TOML")
    ap.add_argument("--cycle", default="case-study", help="whtc, case-study, ftp, seeded-SEED or a CSV path")
    ap.add_argument("--t-start", type=float, default=None, metavar="S", help="start of the excerpt [s] (default: cycle start)")
    ap.add_argument("--duration", type=float, default=None, metavar="S", help="length of the excerpt [s] (default: to the end)")
    ap.add_argument("--plant", default="hierarchical", choices=["hierarchical", "surrogate"],
                    help="closed loop: the hierarchical multi-rate loop (default) or the RNN surrogate")
    ap.add_argument("--out", type=Path, default=Path("out/tradeoff"), help="output folder")
    ap.add_argument("--no-figures", action="store_true", help="skip the figures")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_executor_arguments(ap)


def build_parser(prog: str = "bench tradeoff") -> argparse.ArgumentParser:
    """Return the argument parser of ``lmpc bench tradeoff`` (the options of :func:`add_arguments`)."""
    ap = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0])
    add_arguments(ap)
    return ap


def _window(a: argparse.Namespace) -> tuple[float, float] | None:
    """``--t-start``/``--duration`` as the sweep's ``(t0, t1)`` excerpt (``None``: the whole cycle)."""
    if a.t_start is None and a.duration is None:
        return None
    t0 = float(a.t_start or 0.0)
    return (t0, t0 + a.duration if a.duration is not None else 1e9)   # 1e9 s: to the end (finite for JSON)


def run(a: argparse.Namespace) -> dict[str, Any]:
    """Run (or resume) the sweep from parsed arguments; returns the JSON object."""
    from ..studies.executors import executor_from_args
    from ..studies.tradeoff import run_tradeoff, tradeoff_cells

    cells = tradeoff_cells(full=a.full, variants=a.variants, horizons=a.horizons, tols=a.tols, warm=a.warm,
                           forms=a.forms, backends=a.backends, sqp_iters=a.sqp_iters, scenario=a.scenario,
                           cycle=a.cycle, window=_window(a), plant=a.plant)
    ex = executor_from_args(a)
    try:
        res = run_tradeoff(a.out, cells, executor=ex, progress=not a.no_progress, figures=not a.no_figures)
    finally:
        ex.close()
    out = res.to_json()
    out["executor"] = repr(ex)
    out["outputs"] = {k: str(v) for k, v in res.files.items()}
    return out


def main(argv: list[str] | None = None) -> int:
    """``python bench/tradeoff.py [--plant surrogate] [--full] [--executor serial] [--out DIR]``."""
    a = build_parser().parse_args(argv)
    from ..io import stdout_to_stderr

    with stdout_to_stderr():
        out = run(a)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
