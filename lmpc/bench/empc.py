"""EMPC benchmark (prints one JSON object): rti + OSQP over the WHTC, and rti against IPOPT.

* WHTC closed loop with ``rti`` + OSQP (scenario B by default): whole-loop real-time factor (cycle time /
  wall time; ``realtime_factor_cpu``: cycle time / CPU time of the whole rti run, set-up included, robust
  against the other jobs of a shared machine), EMPC step p50/p99/max [ms] and where the time goes (linearize / QP update / solve / other),
  airpath step p50 when the hierarchical loop runs, peak RSS.
* The same scenario with ``ipopt`` on the case study and a WHTC excerpt: closed-loop metric differences
  ``rti`` vs ``ipopt`` (cumulative NOx, average soot, in %) and the per-step time ratio ipopt / rti.

The loop is the paper's hierarchical one (:func:`lmpc.studies.reproduce.hierarchical_runner`: engine + FNN
every 5 ms, airpath MPC (QP, OSQP) every 20 ms, EMPC every 0.1 s); ``--plant surrogate`` closes it around the
RNN instead (EMPC alone).  The real-time factor is the whole loop's (cycle time / wall time of
``run_closed_loop``), so it includes the plant, the FNN and the airpath MPC.  The soot limit of the scenario
files is used (C/D).  Run it on one core: ``taskset -c 0 lmpc bench empc``.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from typing import Any

import numpy as np


def _model() -> tuple[Any, str]:
    from ..nn import RNN
    from ..studies.reproduce import default_rnn

    try:
        return default_rnn(), "lmpc/resources/models/rnn"
    except Exception:  # noqa: BLE001 - not shipped yet
        rng = np.random.default_rng(0)
        W = [rng.normal(0, 0.4, (15, 6)), rng.normal(0, 0.4, (5, 15)), rng.normal(0, 0.4, (2, 5))]
        for i in range(2):
            W[0][i, i] += 1.0
        b = [rng.normal(0, 0.1, 15), rng.normal(0, 0.1, 5), np.zeros(2)]
        return RNN(W, b, [600.0, 2.0], [700.0, 2.5], [170.0, 0.2, 1400.0, 120.0], [90.0, 0.2, 700.0, 120.0]), \
            "seeded-random RNN 6-15-5-2 (lmpc/resources/models/rnn not shipped)"


def _runner(model: Any, plant: str):
    from ..studies.reproduce import hierarchical_runner, rnn_surrogate_runner

    if plant == "auto":
        try:
            from ..sim import loop  # noqa: F401

            plant = "hierarchical"
        except ImportError:
            plant = "surrogate"
    return (rnn_surrogate_runner(model) if plant == "surrogate" else hierarchical_runner()), plant


def run(scenario: str = "B", solver: str = "osqp", plant: str = "hierarchical", *, whtc_end: float | None = None,
        excerpt: tuple[float, float] = (1200.0, 1400.0), whtc_from: str | None = None,
        skip_ipopt: bool = False) -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`, see the module docstring).

    Raises
    ------
    ConfigurationError
        If ``whtc_from`` holds a run that is not ``rti``.
    """
    from ..cycles import load_cycle
    from ..engine.calibration import default_maps
    from ..errors import ConfigurationError
    from ..io import machine_info, package_versions
    from ..sim.metrics import relative_change
    from ..studies.reproduce import run_case

    model, model_name = _model()
    maps = default_maps()
    runner, plant = _runner(model, plant)
    whtc_full = whtc = load_cycle("whtc")
    if whtc_end:
        whtc = whtc.excerpt(0.0, whtc_end)
    if whtc_from:
        from pathlib import Path

        from ..studies.reproduce import CaseRun

        d = Path(whtc_from) / "runs" / f"whtc_{scenario}"
        case = CaseRun.load(d, table=False)
        if (case.config.get("empc") or {}).get("variant") != "rti":
            raise ConfigurationError(f"{d}: not an rti run (whtc_from expects a reproduce folder of rti runs)")
        stats, metrics = case.stats, case.require_metrics()
        wall = loop_wall = float(case.wall_s)
        cpu = None                                  # not recorded in a reproduce folder
        cycle_s = metrics.duration_s
        source = str(d)
    else:
        t0, c0 = time.perf_counter(), time.process_time()
        r = run_case(whtc, scenario, model=model, maps=maps, runner=runner, variant="rti", solver=solver)
        wall = time.perf_counter() - t0
        cpu = time.process_time() - c0
        loop_wall = r.wall_s or wall
        stats, metrics, cycle_s, source = r.stats, r.require_metrics(), float(whtc.duration), "simulated now"
    sup = stats.get("supervisor")
    ap_stats = stats.get("airpath")
    out: dict[str, Any] = {
        "benchmark": "empc", "scenario": scenario, "solver": solver, "plant": plant, "model": model_name,
        "whtc_run": source, "cycle_s": cycle_s, "wall_s": wall, "loop_wall_s": loop_wall,
        "realtime_factor": float(cycle_s / loop_wall),
        # CPU time of the whole rti run (this process): robust against the other jobs of a shared machine
        "run_cpu_s": cpu, "realtime_factor_cpu": float(cycle_s / cpu) if cpu else None,
        "empc_step_ms_p50": sup.step_ms_p50 if sup else None, "empc_step_ms_p99": sup.step_ms_p99 if sup else None,
        "empc_step_ms_max": sup.step_ms_max if sup else None,
        "empc_phase_ms_p50": dict(sup.phases_ms_p50) if sup else None,
        "empc_statuses": sup.statuses if sup else None, "empc_fallbacks": sup.fallbacks if sup else None,
        "empc_iterations_mean": sup.iterations_mean if sup else None,
        "airpath_step_ms_p50": ap_stats.step_ms_p50 if ap_stats else None,
        "airpath_step_ms_p99": ap_stats.step_ms_p99 if ap_stats else None,
        "whtc_metrics": metrics.to_dict(),
    }
    if sup is not None:
        other = sup.step_ms_p50 - sum(sup.phases_ms_p50.values())
        out["empc_phase_ms_p50"]["other"] = other
    # rti vs ipopt
    comp: dict[str, dict[str, Any]] = {}
    ratios = []
    cut = whtc_full.excerpt(*excerpt)
    cases = () if skip_ipopt else (("case-study", load_cycle("case-study")),
                                   (f"whtc-{excerpt[0]:g}-{excerpt[1]:g}s", cut))
    for name, cyc in cases:
        a = run_case(cyc, scenario, model=model, maps=maps, runner=runner, variant="rti", solver=solver)
        b = run_case(cyc, scenario, model=model, maps=maps, runner=runner, variant="ipopt")
        ch = relative_change(a.require_metrics(), b.require_metrics())
        comp[name] = {"cum_nox_pct": ch["cum_nox_g"], "avg_soot_pct": ch["avg_soot_pct"],
                      "peak_nox_pct": ch["peak_nox_ppm"], "fuel_pct": ch["fuel_g"],
                      "rti_step_ms_p50": a.stats["supervisor"].step_ms_p50,
                      "ipopt_step_ms_p50": b.stats["supervisor"].step_ms_p50,
                      "ipopt_statuses": b.stats["supervisor"].statuses,
                      "rti_step_ms_p99": a.stats["supervisor"].step_ms_p99,
                      "ipopt_step_ms_p99": b.stats["supervisor"].step_ms_p99}
        ratios.append(b.stats["supervisor"].step_ms_p50 / a.stats["supervisor"].step_ms_p50)
    out["rti_vs_ipopt"] = comp
    out["rti_vs_ipopt_cum_nox_pct"] = max((v["cum_nox_pct"] for v in comp.values()), key=abs) if comp else None
    out["rti_vs_ipopt_avg_soot_pct"] = max((v["avg_soot_pct"] for v in comp.values()), key=abs) if comp else None
    out["ipopt_time_ratio"] = float(min(ratios)) if ratios else None
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["goals"] = {"realtime_factor": ">= 25", "empc_step_ms_p50": "<= 0.2", "empc_step_ms_p99": "<= 1",
                    "rti_vs_ipopt": "within 1 %", "ipopt_time_ratio": ">= 50"}
    out["machine"] = machine_info()
    out["versions"] = package_versions()
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON."""
    ap = argparse.ArgumentParser(prog="bench/empc.py", description=__doc__)
    ap.add_argument("--scenario", default="B")
    ap.add_argument("--solver", default="osqp")
    ap.add_argument("--plant", default="hierarchical", choices=["auto", "hierarchical", "surrogate"])
    ap.add_argument("--whtc-end", type=float, default=None, help="seconds of the WHTC for the rti run (default all)")
    ap.add_argument("--excerpt", type=float, nargs=2, default=(1200.0, 1400.0), metavar=("T0", "T1"),
                    help="WHTC excerpt [s] for the ipopt comparison (default 1200-1400 s, 200 s)")
    ap.add_argument("--whtc-from", default=None, metavar="DIR",
                    help="take the WHTC rti run from a finished `lmpc reproduce` folder (DIR/runs/whtc_<scenario>) "
                         "instead of simulating it again (same configuration: rti + OSQP on the hierarchical loop)")
    ap.add_argument("--skip-ipopt", action="store_true", help="only the WHTC rti run")
    a = ap.parse_args(argv)
    out = run(a.scenario, a.solver, a.plant, whtc_end=a.whtc_end, excerpt=tuple(a.excerpt), whtc_from=a.whtc_from,
              skip_ipopt=a.skip_ipopt)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
