r"""``lmpc bench faults``: the closed loop under injected faults (does every run finish, every fault get recorded).

Cases: the case study and a WHTC excerpt, each with the EMPC (scenario B, RTI, OSQP) over the airpath MPC
(QP, OSQP) on the engine plant with the FNN head (:func:`lmpc.studies.reproduce.hierarchical_runner`).  Per
case: one run without faults (the reference of ``cum_nox_change_pct``), then per fault rate (default 1, 10
and 50 %) one run per fault group, and one run with every airpath state doubled for 3 s (the probe of
issue 15) -- plus the same without measurement validation (``gain_x2_unvalidated``: the behaviour before,
for comparison; not counted in the totals and goals).

Fault groups (ASSUMED fault models, seeded; :mod:`lmpc.sim.faults`):

``solver``
    each QP solve of either layer fails with probability ``rate``: a failure status (infeasible,
    max_iterations, numerical_error, time_limit; the solver is not called), an exception (RuntimeError,
    ArithmeticError, ``osqp.OSQPException``) or a non-finite solution reported ``optimal`` (NaN or inf in
    ``x``, returned past the backend's own check -- what a wrapper or a foreign backend may do).  Injected by
    a registered wrapper backend around OSQP (``make_solver("bench-faults:<layer>")``).
``sensor``
    each sample of a layer's measurement (supervisor: ``nox_ppm``/``soot_pct`` every 0.1 s; airpath: the 8
    states every 20 ms) is faulty with probability ``rate``: NaN in one channel, a spike (one channel jumps by
    30-100 % of its range for one sample), or stuck (every channel of the layer frozen for 1 s).  Injected
    through :class:`lmpc.sim.loop.LoopCore`'s ``measurement_faults`` hook, before the validation.

A fault counts as recorded when the step it hit carries a fallback with a failure status (solver faults)
or when the validator recorded a measurement event for it (NaN/spike: that channel at that sample; stuck:
any ``stuck`` event of the layer within the episode).  A stuck reading is only distinguishable while the
operating point moves (:mod:`lmpc.sim.validation`), so stuck episodes in steady operation can go unrecorded;
``by_kind`` lists injected/recorded per kind.

Keys: ``cases`` (per case and run: the counts below plus ``cum_nox_g``), ``runs_completed``, ``runs_total``,
``nonfinite_plant_inputs`` (non-finite fuel/EGR/VGT commands logged over all runs), ``fallbacks_recorded``,
``faults_injected``, ``faults_recorded``, ``stuck_unrecorded_at_steady_point`` (stuck episodes not recorded
while the operating point did not move, or cut by the end of the run: a frozen reading equal to the steady value),
``spike_unrecorded_within_rate_limit`` (spikes not recorded that stay in range and within the channel's
physically possible change over the validator's rate window: indistinguishable from a real transient),
``events_recorded``, ``cum_nox_change_pct`` (per case and run,
against the fault-free run), ``goals``.  ``--quick``: 12-s excerpts, rates 10 and 50 %.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

#: statuses whose solution a layer uses
USABLE = ("optimal", "inaccurate")

def _moved(cycle, t0: float, t1: float, dn: float = 30.0, dw: float = 5.0) -> bool:
    """Return whether the operating point moved by the validator's stuck thresholds within ``[t0, t1]``."""
    tt = np.linspace(t0, t1, 31)
    ne, w = np.interp(tt, cycle.time, cycle.n_e), np.interp(tt, cycle.time, cycle.w_inj_trg)
    return bool(np.ptp(ne) > dn or np.ptp(w) > dw)


# ------------------------------------------------------------------------------------------------ one run
def _run(cycle, group: str, rate: float, seed: int, t_gain: float | None = None) -> dict[str, Any]:
    from ..control.airpath import default_solver_options
    from ..errors import ConfigurationError
    from ..sim.faults import GainFault, SensorFaults, SolverFaults, solver_fault_plan
    from ..sim.scenarios import load_scenario
    from ..studies.reproduce import default_rnn, hierarchical_runner, run_case

    solver_plan = SolverFaults(rate, seed) if group == "solver" else None
    hook: SensorFaults | GainFault | None = None
    if group == "sensor":
        hook = SensorFaults(rate, seed)
    elif group.startswith("gain_x2"):
        if t_gain is None:
            raise ConfigurationError(f"fault group {group!r} needs the start time t_gain of the gain fault")
        hook = GainFault(t_gain)
    ap_opts: dict[str, Any] = {}
    over: dict[str, Any] = {}
    if solver_plan is not None:
        ap_opts = {"solver": "bench-faults:airpath", "solver_options": default_solver_options("osqp")}
        over = {"solver": "bench-faults:supervisor", "solver_options": {"polish": False}}
    loop_opts: dict[str, Any] = {"validation": None} if group.endswith("unvalidated") else {}
    runner = hierarchical_runner(emission_head="fnn", airpath_options=ap_opts, measurement_faults=hook, **loop_opts)
    row: dict[str, Any] = {"group": group, "rate_pct": 100.0 * rate, "completed": False}
    t0 = time.perf_counter()
    try:
        with solver_fault_plan(solver_plan):
            run = run_case(cycle, load_scenario("B"), model=default_rnn(), runner=runner, **over)
    except Exception as exc:     # a run that does not finish is the failure this bench measures
        row["error"] = repr(exc)[:300]
        return row
    res = run.result
    row["completed"] = True
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    row["cum_nox_g"] = run.require_metrics().cum_nox_g
    sig = res.signals
    row["nonfinite_plant_inputs"] = int(sum(int(np.sum(~np.isfinite(np.asarray(sig[k], float))))
                                            for k in ("w_inj_mg", "u_egr_cmd", "u_vgt_cmd")))
    sup, ap = res.layers["supervisor"], res.layers["airpath"]
    fb_sup = [str(f) for f in sup["fallback"]]
    fb_ap = [str(f) for f in ap["fallback"]]
    row["fallbacks_recorded"] = int(sum(bool(f) for f in fb_sup) + sum(bool(f) for f in fb_ap))
    mev = [e for e in res.events if e.get("event") == "measurement"]
    row["events_recorded"] = len(res.events)
    injected, recorded, steady_stuck, small_spikes = 0, 0, 0, 0
    by_kind: dict[str, list[int]] = {}

    def count(kind: str, ok: bool) -> None:
        nonlocal injected, recorded
        injected += 1
        recorded += int(ok)
        k = by_kind.setdefault(kind, [0, 0])
        k[0] += 1
        k[1] += int(ok)

    if solver_plan is not None:
        st_sup = [str(s) for s in sup["status"]]
        subs = ("ff_status", "fb_status")
        for layer, j, c, kind in solver_plan.log():
            if layer == "supervisor":
                ok = c < len(fb_sup) and bool(fb_sup[c]) and st_sup[c] not in USABLE
            else:
                col = ap.get(subs[min(j, 1)])
                ok = (col is not None and c < len(col) and str(col[c]) not in USABLE
                      and f"{subs[min(j, 1)][:2]}:" in fb_ap[c])
            count(f"{layer}:{kind}", ok)
    if hook is not None:
        for inj in hook.injected:
            lay, t, kind, ch = inj["layer"], inj["t"], inj["kind"], inj["channel"]
            if kind == "stuck":
                ok = any(e["layer"] == lay and e["kind"] == "stuck" and t - 1e-9 <= e["t"] < t + SensorFaults.STUCK_S
                         for e in mev)
                t_end = min(t + SensorFaults.STUCK_S, float(cycle.time[-1]))
                if not ok and (t_end - t < 0.6 or not _moved(cycle, t, t_end)):
                    steady_stuck += 1     # indistinguishable from a healthy reading at a steady point
            elif kind == "gain_x2" and group.endswith("unvalidated"):
                ok = False                  # nothing checks the readings: the fault passes silently
            elif kind == "gain_x2":
                ok = any(e["layer"] == lay and t - 1e-9 <= e["t"] < t + 3.0 for e in mev)
            else:
                ok = any(e["layer"] == lay and e["channel"] == ch and abs(e["t"] - t) < 1e-9 for e in mev)
                if not ok and kind == "spike" and inj["in_range"] and inj["within_rate"]:
                    small_spikes += 1     # in range and within the channel's physical change over the window
            count(f"{lay}:{kind}", ok)
    row.update({"faults_injected": injected, "faults_recorded": recorded, "stuck_unrecorded_at_steady_point": steady_stuck,
                "spike_unrecorded_within_rate_limit": small_spikes,
                "by_kind": {k: {"injected": v[0], "recorded": v[1]} for k, v in sorted(by_kind.items())}})
    return row


def run(*, quick: bool = False, rates: str | None = None, seed: int = 0, excerpt: float | None = None,
        cases: str = "case-study,whtc", groups: str = "solver,sensor,gain_x2", cpu: int = 0) -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`; module docstring).

    Raises
    ------
    ConfigurationError
        If ``rates``, ``groups``, ``cases`` or ``excerpt`` are not as :func:`main` documents them.
    """
    from ..errors import ConfigurationError
    from ..io import pinned_to_core, stdout_to_stderr
    from ..sim.faults import register_faulty_backends

    try:
        rate_list = [float(r) / 100.0 for r in (rates or ("10,50" if quick else "1,10,50")).split(",")]
    except ValueError:
        raise ConfigurationError(f"--rates must be comma-separated numbers in %, got {rates!r}") from None
    if any(not 0.0 <= r <= 1.0 for r in rate_list):
        raise ConfigurationError(f"--rates must be in [0, 100] %, got {rates!r}")
    group_list = [g for g in groups.split(",") if g]
    bad = sorted(set(group_list) - {"solver", "sensor", "gain_x2"})
    if bad:
        raise ConfigurationError(f"--groups: unknown {bad}; expected solver, sensor, gain_x2")
    excerpt = excerpt if excerpt is not None else (12.0 if quick else None)
    if excerpt is not None and not excerpt >= 4.0:
        raise ConfigurationError(f"--excerpt must be >= 4 s, got {excerpt}")
    register_faulty_backends()
    with pinned_to_core(cpu), stdout_to_stderr():
        return _bench(quick, seed, cases, rate_list, group_list, excerpt)


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON (``--out``: also to a file)."""
    ap = argparse.ArgumentParser(prog="lmpc bench faults", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="12-s excerpts, rates 10 and 50 %%")
    ap.add_argument("--rates", default=None, help="comma-separated fault rates in %% (default 1,10,50)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--excerpt", type=float, default=None, help="seconds of each cycle (default: whole case "
                    "study, 60 s of the WHTC; --quick 12)")
    ap.add_argument("--cases", default="case-study,whtc", help="comma-separated: case-study, whtc")
    ap.add_argument("--groups", default="solver,sensor,gain_x2")
    ap.add_argument("--out", default=None, help="also write the JSON to this file")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this core (-1: no pinning)")
    a = ap.parse_args(argv)
    out = run(quick=a.quick, rates=a.rates, seed=a.seed, excerpt=a.excerpt, cases=a.cases, groups=a.groups,
              cpu=a.cpu)
    text = json.dumps(out, indent=2, default=float)
    print(text)
    if a.out:
        from ..io import write_text_atomic

        write_text_atomic(a.out, text + "\n")
    return 0


def _bench(quick: bool, seed: int, cases: str, rates: list[float], groups: list[str],
           excerpt: float | None) -> dict[str, Any]:
    from ..cycles import case_study, load_cycle
    from ..errors import ConfigurationError

    cycles = {}
    for name in [c for c in cases.split(",") if c]:
        if name == "case-study":
            c = case_study()
            cycles[name] = (c.excerpt(8.0, 8.0 + excerpt) if excerpt else c, 2.0)
        elif name == "whtc":
            c = load_cycle("whtc")
            cycles[name] = (c.excerpt(600.0, 600.0 + (excerpt or 60.0)), 2.0)
        else:
            raise ConfigurationError(f"--cases: unknown {name!r}; expected case-study, whtc")
    out: dict[str, Any] = {"bench": "faults", "quick": bool(quick), "seed": seed,
                           "rates_pct": [100 * r for r in rates], "cases": {}, "cum_nox_change_pct": {}}
    totals = {k: 0 for k in ("runs_completed", "runs_total", "nonfinite_plant_inputs", "fallbacks_recorded",
                             "faults_injected", "faults_recorded", "stuck_unrecorded_at_steady_point",
                             "spike_unrecorded_within_rate_limit",
                             "events_recorded")}
    t_all = time.perf_counter()
    for ci, (name, (cyc, t_gain)) in enumerate(cycles.items()):
        runs: dict[str, Any] = {}
        plan = [("none", 0.0)] + [(g, r) for g in groups if g != "gain_x2" for r in rates]
        if "gain_x2" in groups:
            plan += [("gain_x2", 1.0), ("gain_x2_unvalidated", 1.0)]
        for k, (g, r) in enumerate(plan):
            key = g if g in ("none", "gain_x2", "gain_x2_unvalidated") else f"{g}@{100 * r:g}%"
            row = _run(cyc, g, r, seed + 1000 * k + 100000 * ci, t_gain=float(cyc.time[0]) + t_gain)
            runs[key] = row
            totals["runs_total"] += 1
            if row["completed"]:
                totals["runs_completed"] += 1
                if g == "gain_x2_unvalidated":
                    continue                # the reference without validation: not counted in the goals
                for t in ("nonfinite_plant_inputs", "fallbacks_recorded", "events_recorded"):
                    totals[t] += row[t]
                for t in ("faults_injected", "faults_recorded", "stuck_unrecorded_at_steady_point",
                          "spike_unrecorded_within_rate_limit"):
                    totals[t] += row[t]
        ref = runs["none"].get("cum_nox_g")
        out["cum_nox_change_pct"][name] = {
            k: (round(100.0 * (v["cum_nox_g"] / ref - 1.0), 3) if v.get("completed") and ref else None)
            for k, v in runs.items() if k != "none"}
        out["cases"][name] = {"duration_s": float(cyc.time[-1] - cyc.time[0]), "runs": runs}
    out.update(totals)
    out["wall_s"] = round(time.perf_counter() - t_all, 1)
    out["goals"] = {
        "every_run_completes": totals["runs_completed"] == totals["runs_total"],
        "zero_nonfinite_plant_inputs": totals["nonfinite_plant_inputs"] == 0,
        "every_fault_recorded": totals["faults_recorded"] == totals["faults_injected"],
        "every_distinguishable_fault_recorded": (totals["faults_recorded"] + totals["stuck_unrecorded_at_steady_point"]
                                                 + totals["spike_unrecorded_within_rate_limit"]
                                                 == totals["faults_injected"]),
    }
    return out
