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

``--phases T0 T1`` instead profiles the rti step by sub-phase (:func:`phase_profile`): the hierarchical loop over
WHTC [T0, T1] s is recorded once and replayed through fresh, instrumented EMPCs (wall p50 per call of the
targets, the reachable-set projection, the OCP parameters, the expansion, the prediction Jacobians, the QP
write, the backend update and solve with OSQP's compiled calls inside them, the read-back; each timed call
carries a wrapper call of instrumentation); the replay must give the loop's moves bit for bit
(``max_abs_move_diff`` 0.0).  ``taskset -c 0 lmpc bench empc -- --scenario C --phases 1200 1260``.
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
    from ..status import NESTED_TIMINGS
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
        other = sup.step_ms_p50 - sum(v for k, v in sup.phases_ms_p50.items() if k not in NESTED_TIMINGS)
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


# the sub-phases of the EMPC rti step: (label, owner, method); owner "emp" the EconomicMPC, "mpc" its
# LinearizedMPC, "model" the prediction model, "tr" the sparse transcription, "qp" the QP backend, "reach" the
# reachable set, "osqp" the backend's compiled OSQP workspace
_SUB_PHASES = (
    ("empc targets and bounds", "emp", "_set_targets"), ("reachable-set projection", "reach", "project"),
    ("ocp parameters", "mpc", "_params"), ("expansion (shifted plan)", "mpc", "_expansion"),
    ("prediction jacobians", "model", "jacobians"), ("qp write (transcription)", "tr", "update"),
    ("backend update", "qp", "update"), ("osqp update_data_vec", "osqp", "update_data_vec"),
    ("osqp update_data_mat (scaling, refactorization)", "osqp", "update_data_mat"),
    ("backend solve", "qp", "solve"), ("osqp solve", "osqp", "solve"), ("solution read-back", "tr", "solution"),
)


def _timed(fn: Any, acc: list) -> Any:
    """Return ``fn`` adding its wall time per call to ``acc``."""
    clock = time.perf_counter

    def timed(*a: Any, **k: Any) -> Any:
        t = clock()
        try:
            return fn(*a, **k)
        finally:
            acc.append(clock() - t)
    return timed


class _TimedExt:
    """A proxy of OSQP's compiled workspace (no instance attributes of its own) timing the methods ``names``."""

    def __init__(self, ext: Any, names: dict[str, str], acc: dict[str, list]) -> None:
        self._ext = ext
        for name, label in names.items():
            setattr(self, name, _timed(getattr(ext, name), acc.setdefault(label, [])))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._ext, name)


def phase_profile(scenario: str = "C", excerpt: tuple[float, float] = (1200.0, 1260.0), *, repeats: int = 3,
                  model: Any = None, maps: Any = None) -> dict[str, Any]:
    """Profile the EMPC rti + OSQP step by sub-phase on a recorded WHTC excerpt.

    The hierarchical loop runs over ``excerpt`` once and the EMPC's calls (reset, step, applied input) are
    recorded; they are replayed ``repeats`` times through a fresh EMPC of the same configuration whose
    sub-phases are timed (wall p50 per call in µs: targets, projection, parameters, expansion, prediction
    Jacobians, QP write, backend update / solve with OSQP's compiled calls inside them, read-back).  The
    replay must reproduce the loop's moves exactly (``max_abs_move_diff`` 0.0).
    """
    from ..cycles import load_cycle
    from ..engine.calibration import default_maps
    from ..sim.scenarios import load_scenario
    from ..studies.reproduce import make_supervisor

    if model is None:
        model = _model()[0]
    maps = maps if maps is not None else default_maps()
    sc = load_scenario(scenario)
    runner, _ = _runner(model, "hierarchical")
    sup = make_supervisor(sc, model, maps, variant="rti", solver="osqp")
    log: list[tuple] = []
    step, reset, applied = sup.step, sup.reset, sup.set_applied_input

    def rec_step(m, r=None):
        log.append(("step", {k: (np.array(v) if isinstance(v, np.ndarray) else v) for k, v in dict(m).items()},
                    None if r is None else dict(r)))
        out = step(m, r)
        log.append(("out", np.array(out.u, dtype=float)))
        return out

    def rec_reset(m=None, r=None):
        log.append(("reset", None if m is None else dict(m), None if r is None else dict(r)))
        return reset(m, r)

    def rec_applied(u):
        log.append(("applied", np.array(u, dtype=float)))
        return applied(u)

    sup.step, sup.reset, sup.set_applied_input = rec_step, rec_reset, rec_applied   # type: ignore[method-assign]
    runner(load_cycle("whtc").excerpt(*excerpt), sup)
    ref = np.array([e[1] for e in log if e[0] == "out"])
    acc: dict[str, list] = {}
    totals, iters, diff = [], [], 0.0
    for _ in range(int(repeats)):
        emp = make_supervisor(sc, model, maps, variant="rti", solver="osqp")
        c = emp.controller
        owners = {"emp": emp, "mpc": c, "model": c.ocp.model, "tr": c._tr, "qp": c._solver, "reach": emp._reach}
        wrapped = []          # (object, method): instance attributes set here and removed after the replay
        try:
            for label, owner, meth in _SUB_PHASES:
                obj = owners.get(owner)
                if obj is not None:
                    setattr(obj, meth, _timed(getattr(obj, meth), acc.setdefault(label, [])))
                    wrapped.append((obj, meth))
            moves = []
            for e in log:
                if e[0] == "step":
                    t0 = time.perf_counter()
                    st = emp.step(e[1], e[2])
                    totals.append(time.perf_counter() - t0)
                    iters.append(st.iterations)
                    moves.append(np.array(st.u, dtype=float))
                    ext = getattr(c._solver, "_ext", None)
                    if ext is not None and not isinstance(ext, _TimedExt):   # the workspace exists after setup
                        c._solver._ext = _TimedExt(ext, {m: lab for lab, o, m in _SUB_PHASES if o == "osqp"}, acc)
                elif e[0] == "reset":
                    emp.reset(e[1], e[2])
                else:
                    emp.set_applied_input(e[1])
        finally:
            for obj, meth in wrapped:
                delattr(obj, meth)
        diff = max(diff, float(np.max(np.abs(np.array(moves) - ref))))
    return {"scenario": scenario, "excerpt_s": list(excerpt), "steps": int(ref.shape[0]), "repeats": int(repeats),
            "max_abs_move_diff": diff, "step_us_p50": float(np.percentile(totals, 50) * 1e6),
            "osqp_iterations_mean": float(np.mean(iters)),
            "sub_phases_us_p50": {lab: round(float(np.percentile(acc[lab], 50) * 1e6), 1)
                                  for lab, _, _ in _SUB_PHASES if lab in acc}}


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
    ap.add_argument("--phases", type=float, nargs=2, default=None, metavar=("T0", "T1"),
                    help="instead: profile the rti step by sub-phase on WHTC [T0, T1] s (recorded, replayed; "
                         "phase_profile) and print that JSON")
    ap.add_argument("--repeats", type=int, default=3, help="replays of the recorded excerpt (--phases)")
    a = ap.parse_args(argv)
    if a.phases is not None:
        from ..io import machine_info

        out = {"benchmark": "empc-phases", **phase_profile(a.scenario, tuple(a.phases), repeats=a.repeats),
               "load_avg": list(__import__("os").getloadavg()), "machine": machine_info()}
        print(json.dumps(out, indent=2, default=float))
        return 0
    out = run(a.scenario, a.solver, a.plant, whtc_end=a.whtc_end, excerpt=tuple(a.excerpt), whtc_from=a.whtc_from,
              skip_ipopt=a.skip_ipopt)
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
