r"""``lmpc bench faults``: the closed loop under injected faults -- does every run finish, is every fault recorded?

Cases: the case study and a WHTC excerpt, each with the EMPC (scenario B, RTI, OSQP) over the airpath MPC
(QP, OSQP) on the engine plant with the FNN head (:func:`lmpc.studies.reproduce.hierarchical_runner`).  Per
case: one run without faults (the reference of ``cum_nox_change_pct``), then per fault rate (default 1, 10
and 50 %) one run per fault group, and one run with every airpath state doubled for 3 s (the probe of
issue 15) -- plus the same without measurement validation (``gain_x2_unvalidated``: the behaviour before,
for comparison; not counted in the totals and goals).

Fault groups (ASSUMED fault models, seeded):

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
import math
import time
from typing import Any

import numpy as np

from ..qp.problem import QPSolution, SolveStatus

#: the validator's longest rate allowance (lmpc.sim.validation.MeasurementValidator rate_window_s default)
_RATE_WINDOW_S = 0.15
_FAIL_STATUSES = (SolveStatus.INFEASIBLE, SolveStatus.MAX_ITERATIONS, SolveStatus.NUMERICAL_ERROR,
                  SolveStatus.TIME_LIMIT)
_USABLE = ("optimal", "inaccurate")


class SolverFaults:
    """Fault plan of the solver group: per layer a rate, a seeded generator and the log of injections."""

    def __init__(self, rate: float, seed: int) -> None:
        self.rate = float(rate)
        self.rng = np.random.default_rng(seed)
        self.instances: dict[str, list[FaultyQP]] = {"supervisor": [], "airpath": []}

    def log(self) -> list[tuple[str, int, int, str]]:
        """``(layer, instance index, call index, kind)`` of every injection."""
        return [(layer, j, c, k) for layer, insts in self.instances.items() for j, inst in enumerate(insts)
                for c, k in inst.injected]


_PLAN: dict[str, SolverFaults | None] = {"plan": None}


class FaultyQP:
    """A QP backend wrapper (around OSQP) that injects the faults of the current :class:`SolverFaults`."""

    def __init__(self, layer: str, **options: Any) -> None:
        from ..qp.backends import make_solver

        self.inner = make_solver("osqp", **options)
        self.layer = layer
        self.plan = _PLAN["plan"]
        self.calls = 0
        self.injected: list[tuple[int, str]] = []
        if self.plan is not None:
            self.plan.instances[layer].append(self)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    def solve(self) -> QPSolution:
        c = self.calls
        self.calls += 1
        plan = self.plan
        if plan is None or plan.rng.random() >= plan.rate:
            return self.inner.solve()
        kind = ("status", "exception", "nonfinite")[int(plan.rng.integers(3))]
        self.injected.append((c, kind))
        if kind == "status":
            return QPSolution(status=_FAIL_STATUSES[int(plan.rng.integers(len(_FAIL_STATUSES)))],
                              extras={"reason": "injected (bench faults)"})
        if kind == "exception":
            import osqp

            exc = [RuntimeError("injected"), ArithmeticError("injected"),
                   getattr(osqp, "OSQPException", RuntimeError)(4)][int(plan.rng.integers(3))]
            raise exc
        sol = self.inner.solve()
        n = self.inner._qp.n
        x = np.zeros(n) if sol.x is None else np.array(sol.x, dtype=float)
        x[int(plan.rng.integers(n))] = np.nan if plan.rng.random() < 0.5 else np.inf
        return QPSolution(status=SolveStatus.OPTIMAL, x=x, y=sol.y, objective=sol.objective,
                          iterations=sol.iterations)


def _register() -> None:
    from ..qp.backends import register_solver

    for layer in ("supervisor", "airpath"):
        register_solver(f"bench-faults:{layer}", lambda layer=layer, **o: FaultyQP(layer, **o), overwrite=True)


class SensorFaults:
    """Fault plan of the sensor group: the ``measurement_faults`` hook of the loop and its injection log."""

    STUCK_S = 1.0

    def __init__(self, rate: float, seed: int) -> None:
        from ..sim.validation import default_channels

        self.rate = float(rate)
        self.rng = np.random.default_rng(seed)
        self.specs = {layer: default_channels(layer) for layer in ("supervisor", "airpath")}
        self.stuck: dict[str, tuple[float, Any] | None] = {"supervisor": None, "airpath": None}
        self.injected: list[dict[str, Any]] = []

    def __call__(self, layer: str, t: float, meas: dict[str, Any]) -> dict[str, Any]:
        specs = self.specs[layer]
        ep = self.stuck[layer]
        if layer == "supervisor" and not all(c.name in meas for c in specs):
            return meas
        raw = (np.array(meas["x"], dtype=float) if layer == "airpath"
               else np.array([float(meas[c.name]) for c in specs]))
        if ep is not None and t < ep[0] + self.STUCK_S - 1e-9:
            vals = ep[1].copy()
        else:
            self.stuck[layer] = None
            vals = raw.copy()
            if self.rng.random() < self.rate:
                kind = ("nan", "spike", "stuck")[int(self.rng.integers(3))]
                j = int(self.rng.integers(len(specs)))
                if kind == "stuck":
                    self.stuck[layer] = (t, raw.copy())
                    self.injected.append({"layer": layer, "t": t, "kind": kind, "channel": None})
                else:
                    c = specs[j]
                    jump = 0.0
                    if kind == "nan":
                        vals[j] = math.nan
                    else:
                        jump = (1.0 if self.rng.random() < 0.5 else -1.0) * self.rng.uniform(0.3, 1.0) * (c.hi - c.lo)
                        vals[j] += jump
                    self.injected.append({"layer": layer, "t": t, "kind": kind, "channel": c.name,
                                          "jump": jump, "in_range": bool(c.lo <= vals[j] <= c.hi),
                                          "within_rate": bool(c.max_rate is not None and abs(jump) <= c.max_rate
                                                              * _RATE_WINDOW_S)})
        if np.array_equal(vals, raw, equal_nan=False) and ep is None:
            return meas
        out = dict(meas)
        if layer == "airpath":
            out["x"] = vals
        else:
            for c, v in zip(specs, vals):
                out[c.name] = float(v)
        return out


class GainFault:
    """Every airpath state doubled over ``[t0, t0 + 3 s)`` (the probe of issue 15)."""

    def __init__(self, t0: float) -> None:
        self.t0 = t0
        self.injected = [{"layer": "airpath", "t": t0, "kind": "gain_x2", "channel": None}]

    def __call__(self, layer: str, t: float, meas: dict[str, Any]) -> dict[str, Any]:
        if layer == "airpath" and self.t0 <= t < self.t0 + 3.0:
            meas = dict(meas)
            meas["x"] = 2.0 * np.asarray(meas["x"], dtype=float)
        return meas


def _moved(cycle, t0: float, t1: float, dn: float = 30.0, dw: float = 5.0) -> bool:
    """Did the cycle's operating point move by the validator's stuck thresholds within ``[t0, t1]``?"""
    tt = np.linspace(t0, t1, 31)
    ne, w = np.interp(tt, cycle.time, cycle.n_e), np.interp(tt, cycle.time, cycle.w_inj_trg)
    return bool(np.ptp(ne) > dn or np.ptp(w) > dw)


# ------------------------------------------------------------------------------------------------ one run
def _run(cycle, group: str, rate: float, seed: int, t_gain: float | None = None) -> dict[str, Any]:
    from ..control.airpath import default_solver_options
    from ..sim.scenarios import load_scenario
    from ..studies.reproduce import default_rnn, hierarchical_runner, run_case

    solver_plan = SolverFaults(rate, seed) if group == "solver" else None
    hook = SensorFaults(rate, seed) if group == "sensor" else (GainFault(t_gain) if group.startswith("gain_x2")
                                                               else None)
    _PLAN["plan"] = solver_plan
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
        run = run_case(cycle, load_scenario("B"), model=default_rnn(), runner=runner, **over)
    except Exception as exc:     # a run that does not finish is the failure this bench measures
        row["error"] = repr(exc)[:300]
        return row
    finally:
        _PLAN["plan"] = None
    res = run.result
    row["completed"] = True
    row["wall_s"] = round(time.perf_counter() - t0, 2)
    row["cum_nox_g"] = run.metrics.cum_nox_g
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
                ok = c < len(fb_sup) and bool(fb_sup[c]) and st_sup[c] not in _USABLE
            else:
                col = ap.get(subs[min(j, 1)])
                ok = (col is not None and c < len(col) and str(col[c]) not in _USABLE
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


def main(argv: list[str] | None = None) -> int:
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
    args = ap.parse_args(argv)
    from ..errors import ConfigurationError

    try:
        rates = [float(r) / 100.0 for r in (args.rates or ("10,50" if args.quick else "1,10,50")).split(",")]
    except ValueError:
        raise ConfigurationError(f"--rates must be comma-separated numbers in %, got {args.rates!r}") from None
    if any(not 0.0 <= r <= 1.0 for r in rates):
        raise ConfigurationError(f"--rates must be in [0, 100] %, got {args.rates!r}")
    groups = [g for g in args.groups.split(",") if g]
    bad = sorted(set(groups) - {"solver", "sensor", "gain_x2"})
    if bad:
        raise ConfigurationError(f"--groups: unknown {bad}; expected solver, sensor, gain_x2")
    excerpt = args.excerpt if args.excerpt is not None else (12.0 if args.quick else None)
    if excerpt is not None and not excerpt >= 4.0:
        raise ConfigurationError(f"--excerpt must be >= 4 s, got {excerpt}")
    _register()
    from ..io import pinned_to_core, stdout_to_stderr

    with pinned_to_core(args.cpu), stdout_to_stderr():
        out = _bench(args, rates, groups, excerpt)
    text = json.dumps(out, indent=2, default=float)
    print(text)
    if args.out:
        from ..io import write_text_atomic

        write_text_atomic(args.out, text + "\n")
    return 0


def _bench(args, rates, groups, excerpt) -> dict[str, Any]:
    from ..cycles import case_study, load_cycle
    from ..errors import ConfigurationError
    from ..studies.reproduce import _excerpt

    cycles = {}
    for name in [c for c in args.cases.split(",") if c]:
        if name == "case-study":
            c = case_study()
            cycles[name] = (_excerpt(c, 8.0, 8.0 + excerpt) if excerpt else c, 2.0)
        elif name == "whtc":
            c = load_cycle("whtc")
            cycles[name] = (_excerpt(c, 600.0, 600.0 + (excerpt or 60.0)), 2.0)
        else:
            raise ConfigurationError(f"--cases: unknown {name!r}; expected case-study, whtc")
    out: dict[str, Any] = {"bench": "faults", "quick": bool(args.quick), "seed": args.seed,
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
            row = _run(cyc, g, r, args.seed + 1000 * k + 100000 * ci, t_gain=float(cyc.time[0]) + t_gain)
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
