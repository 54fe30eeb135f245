r"""State estimation in the closed loop: the runs, the convergence and tracking measures, the step timing.

The pieces of ``lmpc bench estimation`` (:mod:`lmpc.bench.estimation`) and of the state-estimation notebook:

* :func:`run_estimation_case` -- one run of the hierarchical loop (plant + FNN head every 5 ms, airpath MPC
  every 20 ms, the scenario's supervisor every 0.1 s) with the full plant state (``estimator=None``) or an
  estimator on the production sensor set (:mod:`lmpc.estimation.sensors`, seeded), optionally from a wrong
  initial state (:data:`X0_ERROR`: +10 % pressures and turbo speed, -20 % oxygen fractions);
* :func:`convergence_time` -- the time after which every state stays within its band (:data:`STATE_BANDS`:
  3 kPa, 3 kPa, 0.005, 0.005, 3 % of the turbo speed, 1 %, 1 %, 1 %);
* :func:`tracking_rmse` -- RMSE of ``p_im`` and ``chi_egr`` against their set-points;
* :func:`estimator_row` -- the benchmark's row of an estimator run against the full-state reference
  (state RMSE after the first second, tracking ratio, emission changes, convergence, step-time percentiles
  as wall and thread-CPU time, events);
* :func:`open_loop_timing` -- the step time of the estimators alone (EKF, EKF with ``jacobian_every=5``,
  MHE with OSQP).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["STATE_BANDS", "X0_ERROR", "convergence_time", "estimator_row", "open_loop_timing",
           "run_estimation_case", "tracking_rmse"]

STATE_BANDS = {"p_im": 3e3, "p_em": 3e3, "X_Oim": 0.005, "X_Oem": 0.005, "omega_t": None, "u_egr1": 1.0,
               "u_egr2": 1.0, "u_vgt": 1.0}
X0_ERROR = (0.1, 0.1, -0.2, -0.2, 0.1, 0.0, 0.0, 0.0)


def convergence_time(tab: dict[str, np.ndarray]) -> float:
    """Return the time [s] from the first sample after which all states stay within :data:`STATE_BANDS`.

    ``inf`` when the last sample is still outside.
    """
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


def tracking_rmse(res) -> dict[str, float]:
    """Return the RMSE of ``p_im`` [kPa] and ``chi_egr`` [-] against their set-points over a run."""
    s = res.signals
    return {"p_im": float(np.sqrt(np.mean((s["p_im_kpa"] - s["p_im_ref_kpa"]) ** 2))),
            "chi_egr": float(np.sqrt(np.mean((s["chi_egr"] - s["chi_ref"]) ** 2)))}


def run_estimation_case(cycle, scenario: str, estimator: str | None, *, t_start: float | None = None,
                        duration: float | None = None, seed: int = 0, x0_error=None, faults=(),
                        estimator_options: dict | None = None, progress: bool = False):
    """Run the closed loop once (``estimator`` None: the full state); returns the :class:`CaseRun`."""
    from .reproduce import hierarchical_runner, run_case

    cyc = cycle
    if t_start is not None or duration is not None:
        t0 = float(cycle.time[0] if t_start is None else t_start)
        t1 = float(cycle.time[-1]) if duration is None else t0 + float(duration)
        cyc = cycle.excerpt(t0, t1)
    eo = dict(estimator_options or {})
    eo.update({"seed": seed, "faults": tuple(faults)})
    if x0_error is not None:
        eo["x0_error"] = x0_error
    runner = hierarchical_runner(emission_head="fnn", estimator=estimator, estimator_options=eo if estimator else None)
    return run_case(cyc, scenario, runner=runner, progress=progress)


def estimator_row(name: str, run, ref: dict, ref_track: dict[str, float], conv_s: float) -> dict[str, Any]:
    """Return the benchmark's row of the estimator run ``run`` against the full-state reference ``ref``.

    ``ref`` holds ``cum_nox_g`` and ``avg_soot_pct``, ``ref_track`` the reference's :func:`tracking_rmse`;
    ``conv_s`` is the estimator's :func:`convergence_time` (from its own run).
    """
    from ..engine.model import STATE_NAMES

    res = run.result
    tab = res.layers["estimator"]
    t = np.asarray(tab["t"], float)
    keep = t >= t[0] + 1.0
    rmse = {k: float(np.sqrt(np.mean((np.asarray(tab[f"est_{k}"])[keep] - np.asarray(tab[f"true_{k}"])[keep]) ** 2)))
            for k in STATE_NAMES}
    tr = tracking_rmse(res)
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
    """Return the step time of the estimators alone (no loop around them) [us], wall and thread CPU.

    The plant under random command steps every second, production sensors without the NOx sensor, ``n``
    samples (the first 50 left out); per estimator ``wall_us_p50``, ``wall_us_p90``, ``cpu_us_p50``,
    ``cpu_us_mean``.
    """
    from ..engine.plant import EnginePlant
    from ..estimation import ExtendedKalmanFilter, MovingHorizonEstimator, ProductionSensors

    base = ExtendedKalmanFilter()
    makers: dict[str, Callable[[], ExtendedKalmanFilter | MovingHorizonEstimator]] = {
        "ekf": lambda: ExtendedKalmanFilter(model=base.model),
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
