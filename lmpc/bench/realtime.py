"""Real-time benchmark (prints one JSON object): deadlines on 2 cores for rti + OSQP and for IPOPT.

For each configuration (EMPC ``rti`` + OSQP; EMPC ``ipopt``; the airpath MPC is the QP variant with OSQP in
both) on a WHTC excerpt (default 100-120 s; ``--whole``: the whole WHTC for the fixed run):

* one run at ``--speedup`` (default 1x): per task (``plant`` simulator, ``airpath``, ``supervisor`` = EMPC)
  the deadline misses, latency (release -> result) and jitter (release-time deviation) p50/p99/max, CPU use
  of the process, solver time-limit hits and fallbacks;
* the search for the largest speed-up without a deadline miss of the controller tasks on the excerpt
  (:func:`lmpc.sim.realtime.max_speedup_no_miss`), reported as ``max_speedup_no_miss`` in every row (the
  system's statement), and per task as ``max_speedup_no_miss_task`` (supervisor: a second search on the
  supervisor's misses alone; airpath: from the trials of the first search);
* the one-way latency of the pipe between the two pinned processes.

Rows carry at least ``task``, ``deadline_misses``, ``latency_ms_p50``, ``latency_ms_p99``, ``jitter_ms_p99``,
``cpu_use`` and ``max_speedup_no_miss``.  Measurements on a shared machine are disturbed by the other load
(``load_avg`` is recorded); ``--priority 50`` runs both processes under SCHED_FIFO (needs root).
Same as ``bench/realtime.py`` and ``lmpc bench realtime``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from typing import Any

CONFIGS = (("rti+osqp", "rti", "osqp"), ("ipopt", "ipopt", "osqp"))


def run(*, scenario: str = "B", t_start: float = 100.0, excerpt: float = 20.0, whole: bool = False,
        speedup: float = 1.0, budget_fraction: float | None = None, priority: int | None = None,
        max_speedup: float = 64.0, refine: int = 2, configs: str = "rti+osqp,ipopt", search_on: bool = True,
        emissions: str = "fnn") -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`; module docstring).

    Raises
    ------
    ConfigurationError
        If ``configs`` names a configuration other than those of :data:`CONFIGS`.
    """
    from ..cycles import load_cycle
    from ..errors import ConfigurationError
    from ..io import machine_info, package_versions
    from ..sim.realtime import (
        DEFAULT_BUDGET_FRACTION,
        build_controllers,
        make_emission_head,
        max_speedup_no_miss,
        pipe_latency,
        run_realtime,
    )

    frac = DEFAULT_BUDGET_FRACTION if budget_fraction is None else budget_fraction
    whtc = load_cycle("whtc")
    wanted = [c.strip() for c in configs.split(",") if c.strip()]
    unknown = sorted(set(wanted) - {c[0] for c in CONFIGS})
    if unknown:
        raise ConfigurationError(f"--configs: unknown {unknown}; expected a comma list of "
                                 f"{', '.join(c[0] for c in CONFIGS)}")
    rows: list[dict[str, Any]] = []
    runs: dict[str, Any] = {}
    t_all = time.perf_counter()
    load0 = list(os.getloadavg())
    comm = pipe_latency(priority=priority)
    for name, variant, solver in CONFIGS:
        if name not in wanted:
            continue

        def make(s: float, variant=variant, solver=solver):
            return build_controllers(scenario, variant=variant, solver=solver, speedup=s, budget_fraction=frac)

        opts = {"budget_fraction": frac, "priority": priority, "emissions": make_emission_head(emissions)}
        a, s = make(speedup)
        if whole:
            res = run_realtime(whtc, a, s, speedup=speedup, progress=False, **opts)
        else:
            res = run_realtime(whtc, a, s, speedup=speedup, t_start=t_start, duration=excerpt,
                               progress=False, **opts)
        rt = res.realtime
        if rt is None:
            raise RuntimeError("run_realtime returned no real-time report")
        search = None
        if search_on:
            search = max_speedup_no_miss(make, whtc, t_start=t_start, duration=excerpt,
                                         max_speedup=max_speedup, refine=refine, **opts)
        search_sup = None
        if search_on:
            search_sup = max_speedup_no_miss(make, whtc, t_start=t_start, duration=excerpt,
                                             max_speedup=max_speedup, refine=refine,
                                             tasks=("supervisor",), **opts)
        best = None if search is None else search["max_speedup_no_miss"]
        for r in res.timing_table():
            own = None
            if r["task"] == "supervisor" and search_sup is not None:
                own = search_sup["max_speedup_no_miss"]
            elif r["task"] == "airpath" and search is not None:
                fails = [t["speedup"] for t in search["trials"] if t["airpath_misses"] > 0]
                oks = [t["speedup"] for t in search["trials"] if t["airpath_misses"] == 0
                       and t["speedup"] < min(fails, default=float("inf"))]
                own = max(oks, default=None)
            row = {"config": name, "empc_variant": variant, "solver": solver, **r, "max_speedup_no_miss": best,
                   "max_speedup_no_miss_task": own,
                   "speedup": speedup, "span": "whole WHTC" if whole else
                   f"WHTC {t_start:g}-{t_start + excerpt:g} s"}
            rows.append(row)
        runs[name] = {"no_miss": rt["no_miss"], "controller_misses": rt["controller_misses"], "cpu": rt["cpu"],
                      "time_limits": rt["time_limits"], "wall_s": rt["wall_s"], "sim_s": rt["sim_s"],
                      "search": search, "search_supervisor_only": search_sup}
    out = {"benchmark": "realtime", "scenario": scenario, "budget_fraction": frac, "priority": priority,
           "emissions": emissions,
           "rows": rows, "runs": runs, "pipe": comm, "load_avg_start": load0, "load_avg_end": list(os.getloadavg()),
           "bench_wall_s": time.perf_counter() - t_all,
           "note": "2 cores shared with other jobs: latency/jitter and the speed-up search are disturbed by their load",
           "machine": machine_info(), "versions": package_versions()}
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the real-time benchmark with the command-line options ``argv`` and print its JSON; return the exit code."""
    ap = argparse.ArgumentParser(prog="bench/realtime.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default="B")
    ap.add_argument("--t-start", type=float, default=100.0, help="start of the WHTC excerpt [s]")
    ap.add_argument("--excerpt", type=float, default=20.0, help="length of the WHTC excerpt [s]")
    ap.add_argument("--whole", action="store_true", help="the fixed-speed run over the whole WHTC (30 min at 1x)")
    ap.add_argument("--speedup", type=float, default=1.0, help="speed-up of the fixed run")
    ap.add_argument("--budget-fraction", type=float, default=None)
    ap.add_argument("--priority", type=int, default=None, help="SCHED_FIFO priority (needs root)")
    ap.add_argument("--max-speedup", type=float, default=64.0)
    ap.add_argument("--refine", type=int, default=2)
    ap.add_argument("--configs", default="rti+osqp,ipopt", help="comma list of: rti+osqp, ipopt")
    ap.add_argument("--no-search", action="store_true")
    ap.add_argument("--emissions", default="fnn", choices=["fnn", "em1"], help="emission head of the plant")
    a = ap.parse_args(argv)
    out = run(scenario=a.scenario, t_start=a.t_start, excerpt=a.excerpt, whole=a.whole, speedup=a.speedup,
              budget_fraction=a.budget_fraction, priority=a.priority, max_speedup=a.max_speedup, refine=a.refine,
              configs=a.configs, search_on=not a.no_search, emissions=a.emissions)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
