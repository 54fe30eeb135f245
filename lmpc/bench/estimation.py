r"""Benchmark of state estimation (``lmpc bench estimation``): EKF and MHE from the production sensors.

The hierarchical loop over the whole WHTC, once with the full plant state (the reference) and once per
estimator with the production sensor set (:func:`lmpc.studies.estimation.run_estimation_case`).  Per
estimator (:func:`lmpc.studies.estimation.estimator_row`):

* ``rmse_states`` -- RMSE of estimated against true states (physical units) after the first second;
* ``tracking_rmse_ratio`` -- the RMSE of ``p_im`` and ``chi_egr`` against their set-points, divided by the
  full-state run's (``p_im``, ``chi_egr`` and their mean, ``mean``); goal <= 1.10;
* ``cum_nox_change_pct``, ``avg_soot_change_pct`` -- the true emissions against the full-state run (goal
  within ±2 %);
* ``convergence_s`` -- from a wrong initial state on a 10 s excerpt in closed loop
  (:func:`~lmpc.studies.estimation.convergence_time`); goal <= 1 s;
* ``step_us_p50`` (and p90, p99, max) -- the estimator's own step (time update + measurement update, for
  the MHE the EKF of its arrival cost and the QP) as wall time, and ``step_cpu_us_p50`` as thread CPU
  time, in the closed loop pinned to one core; goals EKF <= 50 us, MHE <= 500 us;
* ``events`` -- the estimator's sensor-fault events of the run (none expected without faults);
* ``open_loop_timing`` -- the step time of the estimators alone
  (:func:`~lmpc.studies.estimation.open_loop_timing`), pinned like the rest.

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
from pathlib import Path
from typing import Any

__all__ = ["main", "run"]


def run(*, quick: bool = False, t_start: float = 100.0, duration: float = 30.0, estimators: str = "ekf,mhe",
        scenario: str = "B", seed: int = 0, cpu: int = 0, reference_json: str | None = None, wait: float = 0.0,
        open_loop: bool = True) -> dict[str, Any]:
    """Return the benchmark's JSON object (the options of :func:`main`).

    Raises
    ------
    ConfigurationError
        If ``estimators`` names anything but ``ekf``/``mhe``, or ``reference_json`` was made for another
        window or scenario.
    """
    from ..cycles import load_cycle
    from ..errors import ConfigurationError
    from ..io import pinned_to_core, stdout_to_stderr
    from ..studies.estimation import (
        X0_ERROR,
        convergence_time,
        estimator_row,
        open_loop_timing,
        run_estimation_case,
        tracking_rmse,
    )

    names = [s.strip() for s in estimators.split(",") if s.strip() and s.strip() != "none"]
    bad = [n for n in names if n not in ("ekf", "mhe")]
    if bad:
        raise ConfigurationError(f"--estimators: expected a comma-separated subset of ekf,mhe (or none: the "
                                 f"reference only), got {estimators!r}")
    cyc = load_cycle("whtc")
    win: dict[str, Any] = {"t_start": t_start, "duration": duration} if quick else {}
    t0 = time.perf_counter()
    ref_path = Path(reference_json) if reference_json else None
    with pinned_to_core(cpu), stdout_to_stderr():
        runs = []
        for n in names:
            conv = run_estimation_case(cyc, scenario, n, t_start=t_start,
                                       duration=min(10.0, duration) if quick else 10.0, seed=seed,
                                       x0_error=X0_ERROR)
            conv_s = convergence_time(conv.result.layers["estimator"])
            runs.append((n, run_estimation_case(cyc, scenario, n, seed=seed, **win), conv_s))
        deadline = time.time() + float(wait)
        while ref_path is not None and not ref_path.is_file() and time.time() < deadline:
            time.sleep(5.0)
        if ref_path is not None and ref_path.is_file():
            refd = json.loads(ref_path.read_text())
            if refd.get("window") != (win or "whole cycle") or refd.get("scenario") != scenario:
                raise ConfigurationError(f"--reference-json {ref_path}: made for another window/scenario "
                                         f"({refd.get('window')}, {refd.get('scenario')})")
        else:
            ref = run_estimation_case(cyc, scenario, None, **win)
            refd = {"window": win or "whole cycle", "scenario": scenario, "estimator": "none (full state)",
                    "tracking_rmse": tracking_rmse(ref.result), "cum_nox_g": ref.metrics.cum_nox_g,
                    "avg_soot_pct": ref.metrics.avg_soot_pct, "wall_s": ref.wall_s}
            if ref_path is not None:
                ref_path.write_text(json.dumps(refd, indent=2))
        rows = [estimator_row(n, r, refd, refd["tracking_rmse"], c) for n, r, c in runs]
        timing = open_loop_timing(300 if quick else 1500) if open_loop else None
    out: dict[str, Any] = {"cycle": "whtc", "window": win or "whole cycle", "scenario": scenario,
                           "sensors": "production (ASSUMED values, lmpc.estimation.sensors)", "seed": seed,
                           "pinned_cpu": cpu,
                           "reference": refd,
                           "goals": {"tracking_rmse_ratio": 1.10, "cum_nox_change_pct": 2.0, "avg_soot_change_pct": 2.0,
                                     "convergence_s": 1.0, "step_us_p50": {"ekf": 50.0, "mhe": 500.0}},
                           "rows": rows, "open_loop_timing": timing, "wall_s": time.perf_counter() - t0}
    if rows:
        out.update({k: v for k, v in rows[0].items() if k not in out})
    return out


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON (``--out``: also to a file)."""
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
    a = ap.parse_args(argv)
    out = run(quick=a.quick, t_start=a.t_start, duration=a.duration, estimators=a.estimators, scenario=a.scenario,
              seed=a.seed, cpu=a.cpu, reference_json=a.reference_json, wait=a.wait,
              open_loop=not a.no_open_loop_timing)
    text = json.dumps(out, indent=2, default=float)
    if a.out:
        Path(a.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
