r"""Benchmark of state estimation (``lmpc bench estimation``): EKF and MHE from the production sensors.

The hierarchical loop (plant + FNN head every 5 ms, airpath MPC every 20 ms, the scenario's supervisor
every 0.1 s) over the whole WHTC, once with the full plant state (the reference) and once per estimator
with the production sensor set (:mod:`lmpc.estimation.sensors`, seeded).  Per estimator:

* ``rmse_states`` -- RMSE of estimated against true states (physical units) after the first second;
* ``tracking_rmse_ratio`` -- the RMSE of ``p_im`` and ``chi_egr`` against their set-points, divided by the
  full-state run's (``p_im``, ``chi_egr`` and their mean, ``mean``); goal <= 1.10;
* ``cum_nox_change_pct``, ``avg_soot_change_pct`` -- the true emissions against the full-state run (goal
  within ±2 %);
* ``convergence_s`` -- from a wrong initial state (+10 % pressures and turbo speed, -20 % oxygen
  fractions) on a 10 s excerpt in closed loop: the time after which every state stays within its band
  (3 kPa, 3 kPa, 0.005, 0.005, 3 % of the turbo speed, 1 %, 1 %, 1 %); goal <= 1 s;
* ``step_us_p50`` (and p90, p99, max) -- the estimator's own step (time update + measurement update, for
  the MHE the EKF of its arrival cost and the QP) as wall time, and ``step_cpu_us_p50`` as thread CPU
  time, in the closed loop pinned to one core; goals EKF <= 50 us, MHE <= 500 us;
* ``events`` -- the estimator's sensor-fault events of the run (none expected without faults);
* ``open_loop_timing`` -- the step time of the estimators alone (:func:`open_loop_timing`: EKF, EKF with
  ``jacobian_every=5``, MHE with OSQP), pinned like the rest.

``--quick`` runs an excerpt (``--t-start``, default 100 s, ``--duration``, default 30 s) instead of the
whole cycle.  ``main(argv)`` prints one JSON object: ``reference`` (the full-state run), ``rows`` (one per
estimator) and, at top level, the keys of the first estimator's row (``estimator``, ``rmse_states``,
``tracking_rmse_ratio``, ``cum_nox_change_pct``, ``avg_soot_change_pct``, ``step_us_p50``, ...).
The machine this runs on may be shared: see ``step_cpu_us_p50``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

__all__ = ["main", "convergence_time", "open_loop_timing", "run_estimation_case"]

STATE_BANDS = {"p_im": 3e3, "p_em": 3e3, "X_Oim": 0.005, "X_Oem": 0.005, "omega_t": None, "u_egr1": 1.0,
               "u_egr2": 1.0, "u_vgt": 1.0}
X0_ERROR = (0.1, 0.1, -0.2, -0.2, 0.1, 0.0, 0.0, 0.0)


def convergence_time(tab: dict[str, np.ndarray]) -> float:
    """Time [s] from the first estimator sample after which all states stay within :data:`STATE_BANDS`."""
    t = np.asarray(tab["t"], float)
    inside = np.ones(t.size, bool)
    for k, band in STATE_BANDS.items():
        err = np.abs(np.asarray(tab[f"est_{k}"]) - np.asarray(tab[f"true_{k}"]))
        b = 0.03 * np.abs(np.asarray(tab[f"true_{k}"])) if band is None else band
        inside &= err <= b
    if inside.all():
        return 0.0
    last_out = int(np.flatnonzero(~inside)[-1])
    if last_out == t.size - 1:
        return float("inf")
    return float(t[last_out + 1] - t[0] + (t[1] - t[0]))


def _tracking(res) -> dict[str, float]:
    s = res.signals
    return {"p_im": float(np.sqrt(np.mean((s["p_im_kpa"] - s["p_im_ref_kpa"]) ** 2))),
            "chi_egr": float(np.sqrt(np.mean((s["chi_egr"] - s["chi_ref"]) ** 2)))}


def run_estimation_case(cycle, scenario: str, estimator: str | None, *, t_start: float | None = None,
                        duration: float | None = None, seed: int = 0, x0_error=None, faults=(),
                        estimator_options: dict | None = None, progress: bool = False):
    """One closed-loop run (``estimator`` None: the full state); returns the :class:`CaseRun`."""
    from ..studies.reproduce import _excerpt, hierarchical_runner, run_case

    cyc = cycle
    if t_start is not None or duration is not None:
        t0 = float(cycle.time[0] if t_start is None else t_start)
        t1 = float(cycle.time[-1]) if duration is None else t0 + float(duration)
        cyc = _excerpt(cycle, t0, t1)
    eo = dict(estimator_options or {})
    eo.update({"seed": seed, "faults": tuple(faults)})
    if x0_error is not None:
        eo["x0_error"] = x0_error
    runner = hierarchical_runner(emission_head="fnn", estimator=estimator, estimator_options=eo if estimator else None)
    return run_case(cyc, scenario, runner=runner, progress=progress)


def _estimator_row(name: str, run, ref: dict, ref_track: dict[str, float], conv_s: float) -> dict[str, Any]:
    from ..engine.model import STATE_NAMES

    res = run.result
    tab = res.layers["estimator"]
    t = np.asarray(tab["t"], float)
    keep = t >= t[0] + 1.0
    rmse = {k: float(np.sqrt(np.mean((np.asarray(tab[f"est_{k}"])[keep] - np.asarray(tab[f"true_{k}"])[keep]) ** 2)))
            for k in STATE_NAMES}
    tr = _tracking(res)
    ratio = {k: tr[k] / ref_track[k] if ref_track[k] > 0 else float("nan") for k in tr}
    ratio["mean"] = float(np.mean([ratio["p_im"], ratio["chi_egr"]]))
    step = 1e3 * np.asarray(tab["estimator_ms"], float)
    cpu = 1e3 * np.asarray(tab["estimator_cpu_ms"], float)
    m = run.metrics
    ev = [e for e in res.events if e.get("layer") == "estimator"]
    statuses: dict[str, int] = {}
    for s in tab["status"]:
        statuses[str(s)] = statuses.get(str(s), 0) + 1
    return {"estimator": name, "rmse_states": rmse,
            "rmse_units": {"p_im": "Pa", "p_em": "Pa", "X_Oim": "-", "X_Oem": "-", "omega_t": "rad/s",
                           "u_egr1": "%", "u_egr2": "%", "u_vgt": "%"},
            "tracking_rmse": tr, "tracking_rmse_ratio": ratio,
            "cum_nox_g": m.cum_nox_g, "avg_soot_pct": m.avg_soot_pct,
            "cum_nox_change_pct": 100.0 * (m.cum_nox_g / ref["cum_nox_g"] - 1.0),
            "avg_soot_change_pct": 100.0 * (m.avg_soot_pct / ref["avg_soot_pct"] - 1.0),
            "convergence_s": conv_s,
            "step_us_p50": float(np.percentile(step, 50)), "step_us_p90": float(np.percentile(step, 90)),
            "step_us_p99": float(np.percentile(step, 99)), "step_us_max": float(step.max()),
            "step_cpu_us_p50": float(np.percentile(cpu, 50)),
            "block_step_us_p50": float(1e3 * np.percentile(np.asarray(tab["total_ms"], float), 50)),
            "steps": int(t.size), "statuses": statuses, "events": len(ev), "events_first": ev[:5],
            "wall_s": run.wall_s}


def open_loop_timing(n: int = 1500, seed: int = 1) -> dict[str, dict[str, float]]:
    """Step time of the estimators alone (no loop around them): the plant under random command steps every
    second, production sensors without the NOx sensor, ``n`` samples; wall and thread-CPU percentiles [us]."""
    from ..engine.plant import EnginePlant
    from ..estimation import ExtendedKalmanFilter, MovingHorizonEstimator, ProductionSensors

    base = ExtendedKalmanFilter()
    makers = {"ekf": lambda: ExtendedKalmanFilter(model=base.model),
              "ekf_jacobian_every_5": lambda: ExtendedKalmanFilter(model=base.model, jacobian_every=5),
              "mhe_osqp_M10": lambda: MovingHorizonEstimator(10, ekf=ExtendedKalmanFilter(model=base.model))}
    out = {}
    for name, mk in makers.items():
        est = mk()
        plant = EnginePlant()
        plant.reset(u0=(100.0, 40.0, 60.0, 1500.0), steady=True)
        sens = ProductionSensors(seed=seed, nox=False)
        sens.reset(plant.outputs())
        est.reset(plant.x, (40.0, 60.0))
        rng = np.random.default_rng(seed)
        ue, uv, w, ne = 40.0, 60.0, 100.0, 1500.0
        wall, cpu = [], []
        for k in range(n):
            if k % 50 == 0:
                ue, uv, w, ne = rng.uniform(10, 70), rng.uniform(30, 90), rng.uniform(40, 180), rng.uniform(1000, 2000)
            plant.step(w, ue, uv, ne, n_steps=4)
            r = sens.step(plant.outputs())
            y = np.array([r[c] for c in est.channels])
            t0, c0 = time.perf_counter(), time.thread_time()
            est.predict((ue, uv), (ne, w))
            est.correct(y)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        wa, ca = 1e6 * np.array(wall[50:]), 1e6 * np.array(cpu[50:])
        out[name] = {"wall_us_p50": float(np.median(wa)), "wall_us_p90": float(np.percentile(wa, 90)),
                     "cpu_us_p50": float(np.median(ca)), "cpu_us_mean": float(ca.mean())}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="lmpc bench estimation", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="an excerpt (--t-start, --duration) instead of the whole WHTC")
    ap.add_argument("--t-start", type=float, default=100.0, help="with --quick: start of the excerpt [s] (100)")
    ap.add_argument("--duration", type=float, default=30.0, help="with --quick: length of the excerpt [s] (30)")
    ap.add_argument("--estimators", default="ekf,mhe", help="comma-separated subset of ekf,mhe (ekf,mhe)")
    ap.add_argument("--scenario", default="B", help="supervisor scenario: A-D (EMPC) or baseline (B)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and offsets (0)")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: no pinning) (0)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    ap.add_argument("--reference-json", default=None, metavar="PATH",
                    help="the full-state reference: read from PATH when it exists (waiting up to --wait s for "
                         "another process to write it), else run it and write it there (to split the runs)")
    ap.add_argument("--wait", type=float, default=0.0, help="seconds to wait for --reference-json (0)")
    ap.add_argument("--no-open-loop-timing", action="store_true",
                    help="skip the step timing of the estimators alone (open_loop_timing)")
    args = ap.parse_args(argv)
    from ..cycles import load_cycle
    from ..errors import ConfigurationError
    from ..io import pinned_to_core, stdout_to_stderr

    names = [s.strip() for s in args.estimators.split(",") if s.strip() and s.strip() != "none"]
    bad = [n for n in names if n not in ("ekf", "mhe")]
    if bad:
        raise ConfigurationError(f"--estimators: expected a comma-separated subset of ekf,mhe (or none: the "
                                 f"reference only), got {args.estimators!r}")
    cyc = load_cycle("whtc")
    win = {"t_start": args.t_start, "duration": args.duration} if args.quick else {}
    t0 = time.perf_counter()
    from pathlib import Path

    ref_path = Path(args.reference_json) if args.reference_json else None
    with pinned_to_core(args.cpu), stdout_to_stderr():
        runs = []
        for n in names:
            conv = run_estimation_case(cyc, args.scenario, n, t_start=args.t_start,
                                       duration=min(10.0, args.duration) if args.quick else 10.0, seed=args.seed,
                                       x0_error=X0_ERROR)
            conv_s = convergence_time(conv.result.layers["estimator"])
            runs.append((n, run_estimation_case(cyc, args.scenario, n, seed=args.seed, **win), conv_s))
        deadline = time.time() + float(args.wait)
        while ref_path is not None and not ref_path.is_file() and time.time() < deadline:
            time.sleep(5.0)
        if ref_path is not None and ref_path.is_file():
            refd = json.loads(ref_path.read_text())
            if refd.get("window") != (win or "whole cycle") or refd.get("scenario") != args.scenario:
                raise ConfigurationError(f"--reference-json {ref_path}: made for another window/scenario "
                                         f"({refd.get('window')}, {refd.get('scenario')})")
        else:
            ref = run_estimation_case(cyc, args.scenario, None, **win)
            refd = {"window": win or "whole cycle", "scenario": args.scenario, "estimator": "none (full state)",
                    "tracking_rmse": _tracking(ref.result), "cum_nox_g": ref.metrics.cum_nox_g,
                    "avg_soot_pct": ref.metrics.avg_soot_pct, "wall_s": ref.wall_s}
            if ref_path is not None:
                ref_path.write_text(json.dumps(refd, indent=2))
        rows = [_estimator_row(n, run, refd, refd["tracking_rmse"], c) for n, run, c in runs]
        timing = open_loop_timing(300 if args.quick else 1500) if not args.no_open_loop_timing else None
    out: dict[str, Any] = {"cycle": "whtc", "window": win or "whole cycle", "scenario": args.scenario,
                           "sensors": "production (ASSUMED values, lmpc.estimation.sensors)", "seed": args.seed,
                           "pinned_cpu": args.cpu,
                           "reference": refd,
                           "goals": {"tracking_rmse_ratio": 1.10, "cum_nox_change_pct": 2.0, "avg_soot_change_pct": 2.0,
                                     "convergence_s": 1.0, "step_us_p50": {"ekf": 50.0, "mhe": 500.0}},
                           "rows": rows, "open_loop_timing": timing, "wall_s": time.perf_counter() - t0}
    if rows:
        out.update({k: v for k, v in rows[0].items() if k not in out})
    text = json.dumps(out, indent=2, default=float)
    if args.out:
        from pathlib import Path

        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
