r"""Benchmark of the airpath MPC in the closed loop: tracking quality and per-step time per backend.

The case-study trace (tip-in, tip-out, speed ramp) with the set-points of the calibration maps
(:class:`~lmpc.control.baseline.MapSupervisor`), the plant at 5 ms and the airpath MPC at 20 ms.  For
each variant (QP backends on the sparse or condensed QP, and IPOPT on the same OCPs):

* ``rmse_pim_kpa``, ``rmse_chi_egr`` - RMSE of actual against set-point over the run;
* ``settle_pim_s``, ``settle_chi_s`` - the longest settling time after a set-point change (into a
  band of 2 kPa / 0.005 and staying there until the next change);
* ``travel_egr_pct``, ``travel_vgt_pct`` - total actuator travel :math:`\sum |\Delta u|`;
* ``step_ms_p50``, ``step_ms_p99`` - airpath step wall time (both sub-problems, target, linearization,
  transcription update, solve), plus the same per phase, statuses and fallbacks; ``step_cpu_ms_p50``,
  ``step_cpu_ms_p99`` - the step's CPU time (``time.thread_time``; robust on a shared machine).

``per_backend`` maps every variant to its step times and RMSEs.  ``osqp/rti-every-step`` is the previous
default (Jacobians and a refactorization every step, OSQP ``check_termination=5``) for a before/after
comparison in the same run.

The process is pinned to one core (``--cpu``, default 0; -1: no pinning).  ``main(argv)`` prints one JSON object with ``rows`` (one per variant) and at top level the fastest QP
row's ``backend``, ``rmse_pim_kpa``, ``rmse_chi_egr``, ``step_ms_p50``, ``step_ms_p99`` and
``ipopt_step_ms_p50``, the ratio to IPOPT and the RMSE ratios against IPOPT.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

__all__ = ["main", "run", "run_variant", "VARIANTS"]


def _row_keys(m: dict[str, Any]) -> dict[str, Any]:
    """Return the issue's key names (``settling_s_*``, ``actuator_travel_*``) next to the detailed ones."""
    return {"settling_s_pim": m["settle_pim_s"], "settling_s_chi": m["settle_chi_s"],
            "actuator_travel_egr_pct": m["travel_egr_pct"], "actuator_travel_vgt_pct": m["travel_vgt_pct"]}


VARIANTS: dict[str, dict[str, Any]] = {
    "osqp": {"solver": "osqp"},
    "clarabel": {"solver": "clarabel"},
    "qpsolvers:daqp/condensed": {"solver": "qpsolvers:daqp", "condensed": True},
    "osqp/delays-none": {"solver": "osqp", "delays": "none"},
    "osqp/fb-own-linearization": {"solver": "osqp", "fb_linearization": "own"},
    # the previous defaults (classical RTI: Jacobians and a KKT refactorization every step, OSQP checking
    # termination every 5 iterations), for a before/after comparison in one run
    "osqp/rti-every-step": {"solver": "osqp", "relinearize_every": 1, "solver_options": {"check_termination": 5}},
    "ipopt": {"variant": "ipopt"},
}


def run_variant(name: str, cycle, *, N: int, t_start: float | None, duration: float | None) -> dict[str, Any]:
    """Return one row of the benchmark: the variant ``name`` of :data:`VARIANTS` in closed loop over ``cycle``."""
    from ..control.airpath import AirpathMPC
    from ..sim import run_closed_loop
    from ..sim.metrics import tracking_metrics

    kw = dict(VARIANTS[name])
    t0 = time.perf_counter()
    ctrl = AirpathMPC(N=N, **kw)
    build = time.perf_counter() - t0
    cpu: list[float] = []
    step = ctrl.step

    def timed_step(measurement, references):     # CPU time of the step (robust against a shared machine)
        c0 = time.thread_time()
        out = step(measurement, references)
        cpu.append(time.thread_time() - c0)
        return out

    ctrl.step = timed_step  # type: ignore[method-assign]  # this instance's step, wrapped to time it
    res = run_closed_loop(cycle, ctrl, t_start=t_start, duration=duration, progress=False)
    st = res.layer_stats("airpath")
    c_ms = np.asarray(cpu) * 1e3
    m = tracking_metrics(res)
    row = {"backend": name, **m, **_row_keys(m), "step_ms_p50": st["total_ms_p50"], "step_ms_p99": st["total_ms_p99"],
           "step_ms_max": st["total_ms_max"],
           "step_cpu_ms_p50": float(np.percentile(c_ms, 50)), "step_cpu_ms_p99": float(np.percentile(c_ms, 99)),
           "relinearize_every": ctrl.relinearize_every, "solver_options": ctrl.solver_options,
           "phases_ms_p50": {k[:-7]: v for k, v in st.items() if k.endswith("_ms_p50") and not k.startswith("total")},
           "statuses": st["statuses"], "fallbacks": st["fallbacks"], "iterations_p50": st.get("iterations_p50"),
           "steps": st["steps"], "build_s": build, "wall_s": res.config["wall_s"],
           "realtime_factor": res.config["realtime_factor"], "events": len(res.events)}
    return row


def run(trace: str = "case-study", *, start: float | None = None, duration: float | None = None,
        ipopt_duration: float = 20.0, variants=("osqp", "osqp/rti-every-step", "clarabel", "qpsolvers:daqp/condensed",
                                                "ipopt"), horizon: int = 10, cpu: int = 0) -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`; module docstring)."""
    from ..cycles import load_cycle
    from ..io import machine_info, package_versions

    cyc = load_cycle(trace)
    from ..io import pinned_to_core, stdout_to_stderr

    t0 = time.perf_counter()
    rows, cmp_rows = [], {}
    with stdout_to_stderr(), pinned_to_core(cpu):
        for v in variants:
            if v == "ipopt":
                continue
            rows.append(run_variant(v, cyc, N=horizon, t_start=start, duration=duration))
        if "ipopt" in variants:
            ip_row = run_variant("ipopt", cyc, N=horizon, t_start=start, duration=ipopt_duration)
            ip_row["excerpt_s"] = ipopt_duration
            rows.append(ip_row)
            for v in variants:
                if v != "ipopt":
                    cmp_rows[v] = run_variant(v, cyc, N=horizon, t_start=start, duration=ipopt_duration)
    qp_rows = [r for r in rows if r["backend"] != "ipopt" and "delays-none" not in r["backend"]
               and "own" not in r["backend"] and "rti-every-step" not in r["backend"]]
    best = min(qp_rows, key=lambda r: r["step_ms_p50"]) if qp_rows else None
    ip = next((r for r in rows if r["backend"] == "ipopt"), None)
    out: dict[str, Any] = {"benchmark": "airpath", "trace": trace, "horizon": horizon, "rows": rows,
                           "per_backend": {r["backend"]: {k: r[k] for k in ("step_ms_p50", "step_ms_p99", "step_cpu_ms_p50",
                                                                          "step_cpu_ms_p99", "rmse_pim_kpa", "rmse_chi_egr")}
                                           for r in rows}}
    if best is not None:
        out.update({"backend": best["backend"], "rmse_pim_kpa": best["rmse_pim_kpa"], "rmse_chi_egr": best["rmse_chi_egr"],
                    "step_ms_p50": best["step_ms_p50"], "step_ms_p99": best["step_ms_p99"]})
    for r in rows:
        r["ipopt_step_ms_p50"] = ip["step_ms_p50"] if ip is not None else None
    if ip is not None:
        out["ipopt_step_ms_p50"] = ip["step_ms_p50"]
        out["ipopt_optimal_share"] = ip["statuses"].get("optimal", 0) / max(ip["steps"], 1)   # both NLPs optimal
        out["ipopt_excerpt_s"] = ipopt_duration
        out["vs_ipopt_on_excerpt"] = {
            v: {"rmse_pim_ratio": r["rmse_pim_kpa"] / ip["rmse_pim_kpa"],
                "rmse_chi_ratio": r["rmse_chi_egr"] / ip["rmse_chi_egr"],
                "ipopt_time_ratio": ip["step_ms_p50"] / r["step_ms_p50"]} for v, r in cmp_rows.items()}
    out["goals"] = {"step_ms_p50": 0.5, "rmse_within_of_ipopt": 0.10, "ipopt_slower_at_least": 20.0}
    flags: dict[str, Any] = {}
    if best is not None:
        flags["step_ms_p50_met"] = bool(best["step_ms_p50"] <= 0.5)
    if ip is not None and best is not None and best["backend"] in out.get("vs_ipopt_on_excerpt", {}):
        c = out["vs_ipopt_on_excerpt"][best["backend"]]
        flags["rmse_within_10pct_of_ipopt_met"] = bool(c["rmse_pim_ratio"] <= 1.1 and c["rmse_chi_ratio"] <= 1.1)
        flags["ipopt_20x_slower_met"] = bool(c["ipopt_time_ratio"] >= 20.0)
    out["goal_flags"] = flags
    out.update({"wall_s": time.perf_counter() - t0, "cpu": cpu, "machine": machine_info(), "versions": package_versions()})
    return out


def main(argv: list[str] | None = None) -> int:
    """``python bench/airpath.py [--trace case-study] [--duration 20] [--variants ...] [--horizon 10]``."""
    ap = argparse.ArgumentParser(prog="bench airpath", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trace", default="case-study")
    ap.add_argument("--start", type=float, default=None)
    ap.add_argument("--duration", type=float, default=None, help="excerpt length [s] (default: the whole trace)")
    ap.add_argument("--ipopt-duration", type=float, default=20.0,
                    help="IPOPT runs on this excerpt (s) and the QP variants are compared with it on the same one")
    ap.add_argument("--variants", nargs="+", default=["osqp", "osqp/rti-every-step", "clarabel",
                                                      "qpsolvers:daqp/condensed", "ipopt"],
                    choices=list(VARIANTS))
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this core (-1: no pinning)")
    a = ap.parse_args(argv)
    out = run(a.trace, start=a.start, duration=a.duration, ipopt_duration=a.ipopt_duration, variants=a.variants,
              horizon=a.horizon, cpu=a.cpu)
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
