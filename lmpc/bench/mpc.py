"""LinearizedMPC benchmark (prints one JSON object).

The generic controller on the EMPC's OCP against EconomicMPC (built on it: the step time its own layer adds), and on the CSTR example with every variant and
several backends.

* ``empc_ocp``: :class:`lmpc.control.empc.EconomicMPC` (``rti``, OSQP) closes the loop around the shipped RNN
  (the plant is the RNN itself: EMPC alone, as ``--plant surrogate`` of ``lmpc bench empc``) over the case
  study at 0.1 s; at every sample :class:`lmpc.mpc.LinearizedMPC` on the same OCP
  (:func:`~lmpc.control.empc.build_empc_ocp`), the same backend options and the same parameters (map targets,
  the EMPC's held input bounds) solves the same measured state (the EMPC's projection of its set-points onto
  the reachable set, a step after the QP, is switched off).  Reported: step time p50/p99 of both (total and
  per phase), the ratio, and the largest difference of the first moves in the inputs' nominal units, over
  all samples and after the first 10 (the EMPC's controller starts cold from the measured state held,
  ``cold_start="hold"``, the bare one from the rollout of the held input; from there on both solve the same
  QPs).
* ``cstr``: the CSTR example (:mod:`lmpc.examples.cstr`; plant with an ASSUMED 10 % error in k0) in closed
  loop, per controller: step p50/p99 [ms], QP iterations, ISE of the concentration, fallbacks.

Everything runs pinned to one core (``--cpu``, default 0; -1 = no pinning).  ``--quick``: 100 EMPC samples and
40 CSTR samples (the test).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np


def _held_bounds(cfg: Any, p: float, c: float, w: float) -> tuple[np.ndarray, np.ndarray]:
    """Return the EMPC's input bounds with held targets.

    As :class:`~lmpc.control.empc.EMPCConfig` sets them: bands around the map targets inside the reachable
    ranges, the p_im floor, fuel in [fuel_min_fraction w, w].
    """
    plo = max(cfg.p_im_range_kpa[0], p - cfg.p_im_band_kpa[0], min(p, cfg.p_im_floor_kpa))
    phi = min(cfg.p_im_range_kpa[1], p + cfg.p_im_band_kpa[1])
    clo, chi = max(cfg.chi_range[0], c - cfg.chi_band[0]), min(cfg.chi_range[1], c + cfg.chi_band[1])
    w = max(w, 0.0)
    return np.array([min(plo, phi), min(clo, chi), cfg.fuel_min_fraction * w]), np.array([phi, chi, w])


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a) * 1e3, q))


def empc_ocp(samples: int | None = None, solver: str = "osqp") -> dict[str, Any]:
    """EconomicMPC against LinearizedMPC on the same OCP, measurements and parameters (module docstring)."""
    from ..control.empc import EconomicMPC, EMPCConfig, build_empc_ocp
    from ..cycles import load_cycle
    from ..engine.calibration import default_maps
    from ..mpc import LinearizedMPC
    from ..sim.compose import default_rnn

    rnn, maps = default_rnn(), default_maps()
    # the EMPC's projection of its applied set-points onto the reachable set is a step after the QP, outside
    # the OCP: off here, so both controllers apply the first move of the same QP
    # the RNN is the plant here (no airpath, no measured p_im/chi): the paper's prediction model
    cfg = EMPCConfig(variant="rti", solver=solver, reachable_set=False, airpath_lag_s=None)
    emp = EconomicMPC(rnn, maps, cfg)
    gen = LinearizedMPC(build_empc_ocp(rnn, cfg), variant="rti", solver=solver)
    cyc = load_cycle("case-study")
    t = np.arange(0.0, cyc.duration, cfg.dt)
    if samples is not None:
        t = t[:samples]
    ne_t, w_t = np.interp(t, cyc.time, cyc.n_e), np.interp(t, cyc.time, cyc.w_inj_trg)
    unom = np.array([s.nominal for s in rnn.input_specs])
    x = np.array([400.0, 1.0])                      # NOx [ppm], soot [%]: a warm start of the RNN state
    p0, c0 = maps.setpoints(ne_t[0], w_t[0])
    u0 = np.array([float(p0), float(c0), w_t[0]])
    emp.reset({"N_e": ne_t[0], "w_inj_trg": w_t[0]}, {})
    gen.reset(u_prev=u0)
    te: list[float] = []
    tg: list[float] = []
    du: list[float] = []
    phases_e: dict[str, list[float]] = {}
    phases_g: dict[str, list[float]] = {}
    fb = [0, 0]
    for k in range(t.size):
        ne, w = float(ne_t[k]), float(w_t[k])
        p, c = (float(v) for v in maps.setpoints(ne, w))
        a = emp.step({"nox_ppm": x[0], "soot_pct": x[1], "N_e": ne, "w_inj_trg": w}, {"p_im_trg": p, "chi_trg": c})
        lo, hi = _held_bounds(cfg, p, c, w)
        b = gen.step({"x": x, "d": [ne]}, {"p_trg": p, "chi_trg": c, "w_trg": w, "u_lo": lo, "u_hi": hi})
        te.append(a.timings["total"])
        tg.append(b.timings["total"])
        for ph in ("linearize", "update", "solve"):
            phases_e.setdefault(ph, []).append(a.timings.get(ph, 0.0))
            phases_g.setdefault(ph, []).append(b.timings.get(ph, 0.0))
        fb[0] += a.fallback is not None
        fb[1] += b.fallback is not None
        du.append(float(np.max(np.abs(a.u - b.u) / unom)))
        x = rnn.step(x, a.u, [ne])
    return {
        "samples": int(t.size), "solver": solver, "variant": "rti", "plant": "the shipped RNN (EMPC alone)",
        "empc_step_ms_p50": _pct(te, 50), "empc_step_ms_p99": _pct(te, 99),
        "linearized_mpc_step_ms_p50": _pct(tg, 50), "linearized_mpc_step_ms_p99": _pct(tg, 99),
        "step_time_ratio_p50": _pct(tg, 50) / _pct(te, 50),
        "empc_phase_ms_p50": {k: _pct(v, 50) for k, v in phases_e.items()},
        "linearized_mpc_phase_ms_p50": {k: _pct(v, 50) for k, v in phases_g.items()},
        # the first samples differ by the cold start (the EMPC's controller holds x0 along the first expansion,
        # the bare LinearizedMPC rolls the held input out through the model); from there on the same QPs
        "first_move_max_diff_nominal": float(max(du)),
        "first_move_max_diff_nominal_after_10": float(max(du[10:], default=0.0)),
        "fallbacks": {"empc": fb[0], "linearized_mpc": fb[1]},
    }


def cstr(steps: int = 100) -> dict[str, Any]:
    """Run the CSTR example in closed loop with each controller; return the rows (module docstring)."""
    from ..examples.cstr import cstr_model, cstr_ocp, reference_schedule, steady_state
    from ..mpc import LinearizedMPC, simulate
    from ..nmpc import NMPC

    dt = 0.05
    model, plant = cstr_model(dt=dt), cstr_model(dt=dt, k0_scale=1.1)
    ocp = cstr_ocp(model, dt=dt)
    x0, tc0 = steady_state(0.5)
    configs: dict[str, dict[str, Any] | None] = {
        "lti/osqp": dict(variant="lti"), "rti/osqp": dict(), "rti/osqp/frozen3": dict(jacobian_every=3),
        "rti/osqp/velocity": dict(form="velocity"), "rti/clarabel": dict(solver="clarabel"),
        "rti/daqp/condensed": dict(solver="qpsolvers:daqp", transcription="condensed"),
        "sqp/clarabel": dict(variant="sqp", solver="clarabel"), "nmpc/ipopt": None,
    }
    c_ref = np.array([reference_schedule(k, dt)["c_ref"] for k in range(steps)])
    out = {}
    for name, kw in configs.items():
        ctl = NMPC(ocp) if kw is None else LinearizedMPC(ocp, **kw)
        r = simulate(ctl, plant, x0, steps, references=lambda k: reference_schedule(k, dt), u_prev=[tc0],
                     disturbances=np.full((steps, 1), 350.0))
        e = r.x[1:, 0] - c_ref
        out[name] = {"step_ms_p50": r.step_time_ms(50), "step_ms_p99": r.step_time_ms(99),
                     "solve_ms_p50": r.step_time_ms(50, "solve"), "iterations_mean": float(r.iterations.mean()),
                     "ise": float(np.sum(e ** 2) * dt), "T_max_K": float(r.x[:, 1].max()), "fallbacks": r.n_failures}
    return {"steps": steps, "dt_min": dt, "controllers": out}


def main(argv: list[str] | None = None) -> int:
    """Run the MPC benchmark with the command-line options ``argv`` and print its JSON; return the exit code."""
    ap = argparse.ArgumentParser(prog="lmpc bench mpc", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="100 EMPC samples, 40 CSTR samples")
    ap.add_argument("--cpu", type=int, default=0, help="pin to this core (-1: no pinning)")
    ap.add_argument("--solver", default="osqp", help="QP backend of the EMPC comparison")
    args = ap.parse_args(argv)
    from ..io import machine_info, package_versions, pinned_to_core

    with pinned_to_core(args.cpu):
        out: dict[str, Any] = {"benchmark": "mpc", "quick": bool(args.quick), "cpu": args.cpu}
        out["empc_ocp"] = empc_ocp(100 if args.quick else None, args.solver)
        out["cstr"] = cstr(40 if args.quick else 100)
    out["machine"] = machine_info()
    out["versions"] = package_versions()
    print(json.dumps(out, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
