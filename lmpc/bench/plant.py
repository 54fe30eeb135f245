"""Benchmark: open-loop WHTC-length run of the engine plant (RK4, 5 ms) on one core; prints one JSON.

The plant is driven by a *trace source*: a function ``source(duration_s) -> (t, n_e, u_delta, u_egr,
u_vgt)`` of 1-D arrays (time [s], rpm, mg/stroke, %, %), zero-order held by the plant.  The default
source is :func:`whtc_trace`: the WHTC denormalized with the engine envelope, EGR and VGT commands from
the baseline actuator maps (open loop, no airpath controller).  :func:`synthetic_trace` is a
deterministic alternative; ``--source module:function`` selects any other.  The process is pinned to
one core (``--cpu``).

Per airpath period (20 ms = 4 plant steps) the benchmark calls ``plant.step(..., n_steps=4)`` and reads
all outputs (``plant.output_vector()``), as a closed loop would; ``--period-steps 1`` steps every 5 ms.
"""

from __future__ import annotations

import argparse
import importlib
import json
import resource
import sys
import time
from collections.abc import Callable

import numpy as np

TraceSource = Callable[[float], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def synthetic_actuator_map(n_e, u_delta):
    """Smooth stand-in for the calibration maps: EGR/VGT commands [%] from speed [rpm] and fuel [mg]."""
    n = (np.asarray(n_e, float) - 500.0) / 1500.0
    q = np.asarray(u_delta, float) / 250.0
    u_egr = np.clip(60.0 - 45.0 * q + 10.0 * np.sin(3.0 * n), 0.0, 100.0)
    u_vgt = np.clip(35.0 + 30.0 * n + 25.0 * q * q, 20.0, 100.0)
    return u_egr, u_vgt


def synthetic_trace(duration_s: float = 1800.0, seed: int = 0):
    """Deterministic 1 Hz trace: sums of slow sines, speed 600-1900 rpm, fuel 5-220 mg."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s + 1.0, 1.0)
    ph = rng.uniform(0, 2 * np.pi, 6)
    s = (np.sin(2 * np.pi * t / 300 + ph[0]) + 0.5 * np.sin(2 * np.pi * t / 71 + ph[1])
         + 0.25 * np.sin(2 * np.pi * t / 17 + ph[2])) / 1.75
    f = (np.sin(2 * np.pi * t / 97 + ph[3]) + 0.6 * np.sin(2 * np.pi * t / 23 + ph[4])
         + 0.3 * np.sin(2 * np.pi * t / 7 + ph[5])) / 1.9
    n_e = 1250.0 + 650.0 * s
    u_delta = 112.5 + 107.5 * f
    u_egr, u_vgt = synthetic_actuator_map(n_e, u_delta)
    return t, n_e, u_delta, u_egr, u_vgt


def whtc_trace(duration_s: float = 1800.0):
    """Return the WHTC (0.1 s samples) with EGR/VGT commands from the calibration's actuator maps."""
    from ..cycles import load_cycle
    from ..engine.calibration import default_maps

    cyc = load_cycle("whtc").resample(0.1)
    keep = cyc.time <= cyc.time[0] + duration_s + 1e-9
    t, n_e, w = cyc.time[keep], cyc.n_e[keep], cyc.w_inj_trg[keep]
    u_egr, u_vgt = default_maps().actuators(n_e, w)
    return t, n_e, w, u_egr, u_vgt


def _load_source(spec: str | None) -> tuple[TraceSource, str]:
    if not spec or spec == "whtc":
        return whtc_trace, "WHTC + actuator maps (lmpc.bench.plant.whtc_trace)"
    if spec == "synthetic":
        return synthetic_trace, "synthetic (lmpc.bench.plant.synthetic_trace)"
    from ..errors import ConfigurationError

    mod, _, fn = spec.partition(":")
    try:
        src = getattr(importlib.import_module(mod), fn) if mod and fn else None
    except (ImportError, AttributeError) as exc:
        raise ConfigurationError(f"--source {spec!r}: cannot load it ({type(exc).__name__}: {exc})") from None
    if not callable(src):
        raise ConfigurationError(f"--source: expected 'whtc', 'synthetic' or 'module:function' naming a trace "
                                 f"source, got {spec!r}")
    return src, spec


def run(duration_s: float = 1800.0, dt: float = 0.005, period_steps: int = 4,
        source: TraceSource | None = None, source_name: str = "synthetic") -> dict:
    """Simulate ``duration_s`` of the trace ``source`` with the compiled plant; return the timing JSON.

    ``period_steps`` RK4 steps of ``dt`` per call; the JSON has the wall time, the real-time factor, the
    time per step [µs], the machine and the versions.
    """
    from ..engine.plant import EnginePlant
    from ..io import machine_info, package_versions

    source = source or whtc_trace
    t, n_e, ud, ue, uv = (np.asarray(a, float) for a in source(duration_s))
    t_build = time.perf_counter()
    plant = EnginePlant(dt=dt)
    build_s = time.perf_counter() - t_build
    plant.reset(u0=(ud[0], ue[0], uv[0], n_e[0]), steady=True)
    period = period_steps * dt
    n_periods = int(round((t[-1] - t[0]) / period))
    tk = t[0] + np.arange(n_periods) * period
    idx = np.clip(np.searchsorted(t, tk + 1e-9, side="right") - 1, 0, len(t) - 1)
    cmds = np.stack([ud[idx], ue[idx], uv[idx], n_e[idx]], axis=1).tolist()
    log = np.empty((n_periods, len(plant.output_vector())))
    step, outv = plant.step, plant.output_vector
    t0 = time.perf_counter()
    for k in range(n_periods):
        c = cmds[k]
        step(c[0], c[1], c[2], c[3], period_steps)
        log[k] = outv()
    wall = time.perf_counter() - t0
    sim_s = n_periods * period
    from ..engine.model import OUTPUT_INDEX

    return {
        "benchmark": "plant",
        "integrator": "rk4",
        "dt_s": dt,
        "n_steps": n_periods * period_steps,
        "period_steps": period_steps,
        "simulated_s": sim_s,
        "wall_s": wall,
        "realtime_factor": sim_s / wall,
        "us_per_step": wall / (n_periods * period_steps) * 1e6,
        "build_s": build_s,
        "compiled": plant.compiled,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "trace_source": source_name,
        "check": {"mean_M_e_Nm": float(log[:, OUTPUT_INDEX["M_e"]].mean()),
                  "min_lambda_O": float(log[:, OUTPUT_INDEX["lambda_O"]].min()),
                  "finite": bool(np.all(np.isfinite(log)))},
        "machine": machine_info(),
        "versions": package_versions(),
    }


def main(argv: list[str] | None = None) -> int:
    """Run the plant benchmark with the command-line options ``argv`` and print its JSON; return the exit code."""
    ap = argparse.ArgumentParser(prog="lmpc bench plant", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=1800.0, help="simulated seconds (default 1800)")
    ap.add_argument("--dt", type=float, default=0.005, help="RK4 step [s] (default 0.005)")
    ap.add_argument("--period-steps", type=int, default=4, help="plant steps per call (default 4 = 20 ms)")
    ap.add_argument("--source", default="whtc",
                    help="trace source: 'whtc' (default), 'synthetic' or 'module:function'")
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this core (-1: no pinning)")
    args = ap.parse_args(argv)
    from ..io import pinned_to_core

    src, name = _load_source(args.source)
    with pinned_to_core(args.cpu):
        result = run(args.duration, args.dt, args.period_steps, src, name)
    print(json.dumps(result))
    sys.stdout.flush()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
