r"""Set-point steps of the airpath MPC against open-loop actuator steps (``lmpc bench airpath-steps``, ``lmpc diagnose``).

A grid of operating points over the engine's range (speeds 800-1700 rpm, fuel 25/50/75 % of the
full-load fuel at that speed, :func:`operating_points`).  At each one, from the plant's steady state at
the calibration map's actuators clipped to EGR 10-50 %, VGT 30-85 % (the maps sit at the edge of the
actuator box, where half of the steps below have no steady state inside it), six set-point steps to **steady states of the plant itself** (so
jointly reachable by construction, :func:`step_cases`): a p_im-only step (chi held), a chi-only step
(p_im held) and a joint step, each up and down, of :math:`\Delta p_{im} = 6\,\%` of p_im and
:math:`\Delta\chi = \min(0.03, 0.3\,\chi)`.  The actuator positions of each target are solved from the
plant's steady-state equations (:meth:`AirpathModel.steady_target` on the plant's exact model, bounds EGR
0-80 %, VGT 20-100 %); a target outside the box is halved (twice at most) or dropped.

For every case the closed loop (plant at 5 ms, :class:`~lmpc.control.airpath.AirpathMPC` at 20 ms) and the
open-loop step of the actuators to the target's positions are simulated for ``T`` seconds
(:func:`run_case`).  A case whose closed loop or open-loop step is still outside a settling band within the
steady-error window runs again over :data:`EXTEND_FACTOR` times ``T`` (:func:`run_steps`, ``T_s`` in its
rows), so that its settling ratio and steady errors are those of a settled response, not of a cut-off one.
Per output:

* ``settle_*_s`` - 90 % settling time: the last time the output is outside the band
  :math:`\max(0.1\,|\Delta|,\ \text{floor})` around the target (floors 1 kPa and 0.005, so that the
  output that is *not* stepped must stay near its value);
* ``overshoot_pct`` - largest excursion beyond the target in the step's direction, in % of the step
  (outputs whose step is at least the band's floor; :func:`overshoot`);
* ``steady_error_*`` - mean absolute error over the last 0.5 s (:data:`STEADY_WINDOW_S`);
* ``step_ms`` - the controller's wall time per step (and ``step_cpu_ms``, CPU time).

The benchmark runs the closed loops' default :func:`~lmpc.control.airpath.make_airpath` (top-level keys), the
paper's composition ``AirpathMPC()`` (``paper``) and the 1-s composition :meth:`AirpathMPC.long_horizon`
(``long_horizon``) on the same cases.  Summary keys (the issue's goals as
flags in ``goals``): ``settle_ratio_pim_median`` /
``settle_ratio_pim_max`` (MPC over open loop on the cases with a p_im step), ``settle_chi_s_max``,
``overshoot_pct_max``, ``steady_error_pim_kpa_max``, ``steady_error_chi_max``, ``step_ms_p50``,
``cases``, and ``dropped_steps`` (steps without a steady state inside the box) and
``reachable_set_check`` (:func:`reachable_set_check`: how well the stored reachable set describes the
plant) and the settling bound (:func:`settling_bound`, :func:`bound_summary`: the fastest p_im
settling any controller can reach with the actuator box and rate limits, from time-optimal bang-bang
sequences on the plant's own equations).  :func:`weight_study` runs the weight study (the table in docs/airpath.md).  The benchmark
(:mod:`lmpc.bench.airpath_steps`) runs the three controllers, the check and optionally the study on one core.
"""

from __future__ import annotations

import functools
import time
from typing import Any

import numpy as np

from ..control.airpath import rate_limit_default, u_lower_default, u_upper_default
from ..errors import ConfigurationError

__all__ = ["grid_points", "operating_points", "step_cases", "run_case", "run_steps", "summarize", "weight_study",
           "study_choice", "reachable_set_check", "settle_time", "settling_bound", "bound_summary", "overshoot", "controller_factory", "study_table", "GOALS", "DT",
           "STUDY_WEIGHTS", "STUDY_POINTS", "STEADY_WINDOW_S", "EXTEND_FACTOR"]

DT = 0.02
#: the window at the end of a run over which the steady errors are averaged [s]
STEADY_WINDOW_S = 0.5
#: a case not settled within ``T - STEADY_WINDOW_S`` runs again over this multiple of ``T``
EXTEND_FACTOR = 4
FLOOR_PIM_KPA, FLOOR_CHI = 1.0, 0.005
GOALS = {"settle_ratio_pim_median": 0.5, "settle_ratio_pim_max": 1.0, "settle_chi_s_max": 0.5,
         "overshoot_pct_max": 10.0, "steady_error_pim_kpa_max": 0.5, "steady_error_chi_max": 0.002,
         "step_ms_p50": 0.5}
SPEEDS = (800.0, 1100.0, 1400.0, 1700.0)
#: the base actuator positions: the calibration map's, clipped to this part of the box [EGR %, VGT %]
BASE_LO, BASE_HI = np.array([10.0, 30.0]), np.array([50.0, 85.0])
LOAD_FRACTIONS = (0.25, 0.5, 0.75)


def operating_points(speeds=SPEEDS, fractions=LOAD_FRACTIONS, maps=None) -> list[tuple[float, float]]:
    """``(N_e, w_inj)``: each speed at the given fractions of the full-load fuel there (calibration envelope)."""
    from ..engine.calibration import default_maps

    maps = maps or default_maps()
    n_env, u_fl = np.asarray(maps.data["env_n"], float), np.asarray(maps.data["env_u_fl"], float)
    return [(float(n), round(float(f * np.interp(n, n_env, u_fl)), 1)) for n in speeds for f in fractions]


@functools.lru_cache(maxsize=1)
def _exact_model():
    from ..control.airpath_model import build_airpath_model

    return build_airpath_model(n_sub=4, jit=True)       # the plant's own equations (n_fixed_point of the plant)


def grid_points(quick: bool = False) -> list[tuple[float, float]]:
    """Return the bench's operating points: the full grid, or two points at half load for a smoke run."""
    return operating_points(speeds=(1100.0, 1400.0), fractions=(0.5,)) if quick else operating_points()


def step_cases(points, *, dp_frac: float = 0.06, dchi: float = 0.03, maps=None,
               kinds=("p_im", "chi", "joint"), directions=(1, -1),
               dropped: list | None = None) -> list[dict[str, Any]]:
    """Return the set-point steps of the module docstring at each operating point (reachable steady states).

    The steps without a steady state inside the actuator box (even halved twice) are appended to ``dropped``.
    """
    from ..engine.calibration import default_maps
    from ..engine.steady import steady_state

    maps = maps or default_maps()
    am = _exact_model()
    lo, hi = np.array([0.0, 20.0]), np.array([80.0, 100.0])
    cases = []
    for n_e, w in points:
        # the base: the map's actuators pulled into the interior of the box (the maps sit at its edge, where
        # half of the steps have no steady state with the actuators inside the box)
        u0 = np.clip(np.array([float(v) for v in maps.actuators(n_e, w)]), BASE_LO, BASE_HI)
        s0 = steady_state(n_e, w, float(u0[0]), float(u0[1]))
        p0, c0 = float(s0.outputs["p_im_kpa"]), float(s0.outputs["chi_egr"])
        for kind in kinds:
            for sgn in directions:
                for scale in (1.0, 0.5, 0.25):
                    dp = sgn * scale * dp_frac * p0 if kind in ("p_im", "joint") else 0.0
                    dc = sgn * scale * min(dchi, 0.3 * c0) if kind in ("chi", "joint") else 0.0
                    z0 = np.concatenate([s0.x[:5], u0])
                    z, res, _ = am.steady_target(z0, n_e, w, p0 + dp, c0 + dc, lo, hi, max_iter=40, tol=1e-9)
                    if res < 1e-6 and np.all(z[5:] > lo + 0.5) and np.all(z[5:] < hi - 0.5):
                        break
                else:
                    if dropped is not None:
                        dropped.append({"n_e": n_e, "w_inj": w, "kind": kind, "direction": "up" if sgn > 0 else "down",
                                        "p0": p0, "chi0": c0, "u0": u0.tolist(),
                                        "reason": "no steady state with the actuators inside the box"})
                    continue
                u1 = z[5:]
                s1 = steady_state(n_e, w, float(u1[0]), float(u1[1]), x0=s0.x)
                cases.append({"n_e": n_e, "w_inj": w, "kind": kind, "direction": "up" if sgn > 0 else "down",
                              "scale": scale, "u0": u0.tolist(), "u1": u1.tolist(), "p0": p0, "chi0": c0,
                              "p1": float(s1.outputs["p_im_kpa"]), "chi1": float(s1.outputs["chi_egr"])})
    return cases


def reachable_set_check(points, *, n: int = 60, seed: int = 0) -> dict[str, Any]:
    """Check how well the stored reachable set (:mod:`lmpc.engine.reachable`) describes the plant at ``points``.

    * ``coverage`` - fraction of steady states at random actuator positions inside the box that lie in the
      margin-free polygon (the sampling's under-approximation);
    * ``hull_reachable`` - fraction of points drawn uniformly in the (margin-shrunk) polygon that are steady
      states with the actuators inside the box (the convex hull's over-approximation where the image of the
      box is thin or curved).
    """
    from ..engine.reachable import ReachableSet, load_reachable_set
    from ..engine.steady import steady_state
    from ..errors import SolverError

    rs = load_reachable_set()
    loose = ReachableSet(rs.data, margin=0.0)
    am = _exact_model()
    rng = np.random.default_rng(seed)
    lo, hi = np.array([0.0, 20.0]), np.array([80.0, 100.0])
    cov, reach = [], []
    for n_e, w in points:
        for _ in range(n // 2):
            e, v = rng.uniform(2, 78), rng.uniform(22, 98)
            try:
                s = steady_state(n_e, w, e, v)
            except SolverError:
                continue
            cov.append(loose.contains(n_e, w, s.outputs["p_im_kpa"], s.outputs["chi_egr"], tol=1e-6))
        h = rs.support(n_e, w)
        zlo = -h[[len(h) // 2, 3 * len(h) // 4]]
        zhi = h[[0, len(h) // 4]]
        s0 = steady_state(n_e, w, 40.0, 60.0)
        got = 0
        while got < n:
            z = rng.uniform(zlo, zhi)
            if np.any(rs.directions @ z > h):
                continue
            got += 1
            p, c = z * rs.scale
            best = np.inf
            for u0 in ((40.0, 60.0), (10.0, 30.0), (70.0, 90.0), (70.0, 30.0), (10.0, 90.0)):
                zz, res, _ = am.steady_target(np.concatenate([s0.x[:5], u0]), n_e, w, p, c, lo, hi, max_iter=40,
                                              tol=1e-9)
                best = min(best, res)
                if best < 1e-6:
                    break
            reach.append(best < 1e-6)
    return {"coverage": float(np.mean(cov)), "hull_reachable": float(np.mean(reach)), "points": list(points),
            "samples_coverage": len(cov), "samples_hull": len(reach)}


def settle_time(t, y, y1, band) -> float:
    """Return the last time [s] of ``t`` at which ``y`` is outside ``y1 +- band``, plus one step (0 if never)."""
    out = np.abs(y - y1) > band
    return float(t[np.flatnonzero(out)[-1]]) + DT if out.any() else 0.0


def run_case(case: dict[str, Any], ctrl=None, *, T: float = 6.0, inputs: np.ndarray | None = None) -> dict[str, Any]:
    """Simulate one case with the controller ``ctrl`` (None: the open-loop actuator step); metrics.

    ``inputs`` (``(T / DT, 2)`` actuator positions, one row per 20-ms step) replaces the open-loop step
    (used by :func:`settling_bound`).
    """
    from ..engine.plant import EnginePlant

    n_e, w = case["n_e"], case["w_inj"]
    u0, u1 = case["u0"], case["u1"]
    pl = EnginePlant()
    pl.reset(u0=(w, u0[0], u0[1], n_e), steady=True)
    n = int(round(T / DT))
    P, C, t = np.empty(n), np.empty(n), DT * np.arange(1, n + 1)
    refs = {"p_im_ref": case["p1"], "chi_ref": case["chi1"], "n_e": n_e, "w_inj": w}
    wall, cpu, phases, fallbacks = [], [], [], 0
    if ctrl is not None:
        ctrl.reset({"x": pl.x}, refs, u0=u0)
    for k in range(n):
        if ctrl is None:
            u = u1 if inputs is None else inputs[k]
        else:
            t0, c0 = time.perf_counter(), time.thread_time()
            st = ctrl.step({"x": pl.x}, refs)
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            phases.append(st.timings)
            fallbacks += st.fallback is not None
            u = st.u
        pl.step(w, u[0], u[1], n_e, n_steps=4)
        o = pl.outputs()
        P[k], C[k] = o["p_im_kpa"], o["chi_egr"]
    dp, dc = case["p1"] - case["p0"], case["chi1"] - case["chi0"]
    tail = t > T - STEADY_WINDOW_S
    out: dict[str, Any] = {"T_s": float(T),
           "settle_pim_s": settle_time(t, P, case["p1"], max(0.1 * abs(dp), FLOOR_PIM_KPA)),
           "settle_chi_s": settle_time(t, C, case["chi1"], max(0.1 * abs(dc), FLOOR_CHI)),
           "steady_error_pim_kpa": float(np.mean(np.abs(P[tail] - case["p1"]))),
           "steady_error_chi": float(np.mean(np.abs(C[tail] - case["chi1"])))}
    out.update(overshoot(case, P, C))
    if ctrl is not None:
        out.update({"step_ms_p50": float(np.median(wall) * 1e3), "step_ms_max": float(np.max(wall) * 1e3),
                    "step_cpu_ms_p50": float(np.median(cpu) * 1e3), "fallbacks": int(fallbacks),
                    "_wall": wall, "_cpu": cpu, "_phases": phases})
    return out


#: the admissible actuator set of the settling bound: the MPC's box [%] and rate limit [% per 20-ms step]
BOUND_U_LO, BOUND_U_HI = u_lower_default, u_upper_default
BOUND_RATE = rate_limit_default


def _rate_limited(cmd: np.ndarray, u0: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Return the inputs applied when the commands ``cmd`` (M, 2) pass a rate limit ``rate`` from ``u0``."""
    out = np.empty_like(cmd)
    u = np.asarray(u0, float)
    for k in range(cmd.shape[0]):
        u = u + np.clip(cmd[k] - u, -rate, rate)
        out[k] = u
    return out


def settling_bound(case: dict[str, Any], *, T: float = 6.0, u_lower=BOUND_U_LO, u_upper=BOUND_U_HI,
                   rate=BOUND_RATE, coarse: int = 5, brakes=(0, 2, 5, 10)) -> dict[str, Any]:
    r"""Return the fastest 90 % p_im settling found over time-optimal (bang-bang) actuator sequences.

    The physical limit of p_im settling of one case of :func:`step_cases`, with perfect knowledge of the
    plant: the actuator sequences are the bang-bang envelope of a time-optimal control of the box

    * each actuator to a bound or held at the target (``corner``: 8 combinations of {lower, upper, target}
      for EGR and VGT, the target-target one being the open-loop step),
    * held there for ``switch`` steps, then optionally the opposite bounds for ``brake`` steps (the braking
      arc of a time-optimal control), then the target's positions ``u1`` for the rest of ``T``,

    all through the rate limit ``rate`` [% per 20-ms step] and the box ``u_lower``..``u_upper`` (the MPC's).
    Each sequence is rolled out on the plant's own equations (:func:`_exact_model`: the plant's RK4 steps
    and delays, 1e-9 from the plant), the settling time measured exactly as :func:`run_case` does (band
    :math:`\max(0.1|\Delta p|, 1\,\mathrm{kPa})`, the last 20-ms sample outside it, over ``T``).  The switch
    time is searched on a grid of ``coarse`` steps, then to 20 ms around the best; the brakes (in 20-ms
    steps) at the best switch.  The best sequence is re-run on :class:`~lmpc.engine.plant.EnginePlant` and
    that run's metrics are returned (``plant``).

    The result is *achievable* (a sequence the plant was driven with): the best settling of any controller
    is at most this; a controller slower than it is limited by itself, not by the actuators.  It is not a
    lower bound (the search covers one family of sequences; the corners' own first entry into the band,
    ``corner_entry_s``, is often later than the switched sequence's settling, so p_im does not respond
    monotonically and the held corner is not the extreme input).  Returns ``settle_pim_s`` (the plant's),
    ``corner`` (``[egr, vgt]`` positions of the first arc), ``switch_s``, ``brake`` / ``brake_s``,
    ``corner_entry_s``, ``settle_chi_s`` of that sequence (chi is not constrained: a bound for p_im
    alone), ``rollouts`` and ``plant`` (the :func:`run_case` metrics of the plant run).  ``settle_both_s``:
    over the same searched sequences, the earliest time after which p_im *and* chi stay in their bands
    (chi's band as in :func:`run_case`; re-run on the plant), the limit when chi must be held too.
    """
    from ..engine.plant import EnginePlant

    am = _exact_model()
    n_e, w = float(case["n_e"]), float(case["w_inj"])
    u0, u1 = np.asarray(case["u0"], float), np.asarray(case["u1"], float)
    lo, hi, rate = np.asarray(u_lower, float), np.asarray(u_upper, float), np.asarray(rate, float)
    M = int(round(T / DT))
    pl = EnginePlant()
    pl.reset(u0=(w, u0[0], u0[1], n_e), steady=True)
    x0 = am.augment(pl.x, np.full(max(am.D_egr, 1), u0[0]), np.full(max(am.D_vgt, 1), u0[1]))
    D = np.tile([n_e, w], (M, 1))
    t = DT * np.arange(1, M + 1)
    dp = case["p1"] - case["p0"]
    band = max(0.1 * abs(dp), FLOOR_PIM_KPA)
    n_roll = 0

    band_chi = max(0.1 * abs(case["chi1"] - case["chi0"]), FLOOR_CHI)
    both: list = [np.inf, None]                 # the searched sequence that settles p_im *and* chi first

    def settle(cmd: np.ndarray) -> tuple[float, np.ndarray]:
        nonlocal n_roll
        n_roll += 1
        U = _rate_limited(cmd, u0, rate)
        X = am.model.rollout_values(x0, U, D)
        Y = np.asarray(am.model.output_values(X, U, D))
        sp = settle_time(t, Y[:, 0], case["p1"], band)
        sb = max(sp, settle_time(t, Y[:, 1], case["chi1"], band_chi))
        if sb < both[0]:
            both[0], both[1] = sb, cmd.copy()
        return sp, U

    def seq(corner, k, brake=None, kb=0) -> np.ndarray:
        cmd = np.tile(u1, (M, 1))
        cmd[:k] = corner
        if brake is not None and kb:
            cmd[k:k + kb] = brake
        return cmd

    choices = [(lo[i], hi[i], u1[i]) for i in range(2)]
    corners = [np.array([a, b]) for a in choices[0] for b in choices[1]
               if not (a == u1[0] and b == u1[1])]
    # the corner that drives p_im into the band first (held for the whole window)
    entry = {}
    for c in corners:
        U = _rate_limited(np.tile(c, (M, 1)), u0, rate)
        p = np.asarray(am.model.output_values(am.model.rollout_values(x0, U, D), U, D))[:, 0]
        n_roll += 1
        inside = np.flatnonzero(np.abs(p - case["p1"]) <= band)
        entry[tuple(c)] = float(t[inside[0]]) if inside.size else np.inf
    # (settling, first arc, switch step, braking arc, its steps); first the (rate-limited) open-loop step
    best: tuple[float, np.ndarray, int, np.ndarray | None, int] = (settle(seq(u1, 0))[0], u1.copy(), 0, None, 0)
    ranked = sorted(corners, key=lambda c: entry[tuple(c)])
    for c in ranked[:3]:
        if not np.isfinite(entry[tuple(c)]):
            continue
        k_max = min(M, int(round(entry[tuple(c)] / DT)) + 1)
        ks = list(range(1, k_max + 1, coarse))
        vals = [settle(seq(c, k))[0] for k in ks]
        k0 = ks[int(np.argmin(vals))]
        for k in range(max(1, k0 - coarse + 1), min(k_max, k0 + coarse - 1) + 1):
            s = settle(seq(c, k))[0] if k not in ks else vals[ks.index(k)]
            if s < best[0]:
                best = (s, c, k, None, 0)
    if best[2] > 0:                                       # a braking arc after the best switch
        c, k0 = best[1], best[2]
        opposite = np.where(c == lo, hi, np.where(c == hi, lo, u1))
        for k in range(max(1, k0 - 3), min(M, k0 + 3) + 1):
            for kb in brakes:
                if kb:
                    s = settle(seq(c, k, opposite, kb))[0]
                    if s < best[0]:
                        best = (s, c, k, opposite, kb)
    s, c, k, brake, kb = best
    cmd = seq(c, k, brake, kb)
    U = _rate_limited(cmd, u0, rate)
    plant = run_case(case, None, T=T, inputs=U)
    plant_both = run_case(case, None, T=T, inputs=_rate_limited(both[1], u0, rate))
    entry_min = min(entry.values()) if entry else float("nan")
    return {"settle_pim_s": plant["settle_pim_s"], "settle_pim_model_s": float(s), "corner": c.tolist(),
            "switch_s": k * DT, "brake": None if brake is None else brake.tolist(), "brake_s": kb * DT,
            "corner_entry_s": float(entry_min), "settle_chi_s": plant["settle_chi_s"], "rollouts": n_roll,
            "settle_both_s": max(plant_both["settle_pim_s"], plant_both["settle_chi_s"]), "plant": plant}


def bound_summary(cases, bounds, open_loop, mpc_rows=None) -> dict[str, Any]:
    """Return the settling bound's keys of the bench JSON (cases with a p_im step; ``bounds[i]`` None elsewhere).

    ``settle_ratio_pim_bound_median`` / ``_max``: the best settling found by :func:`settling_bound` over
    the open-loop step's (the limit of the issue's ratio goal, 0.5 / 1.0); ``settle_pim_bound_s_median`` /
    ``_max`` [s]; ``settle_ratio_both_bound_median`` / ``_max``: the same with chi held in its band too
    (``settle_both_s``, over the open loop's p_im settling); with ``mpc_rows`` (rows of :func:`run_steps`) also ``settle_ratio_pim_mpc_over_bound_median``.
    """
    idx = [i for i, c in enumerate(cases) if c["kind"] in ("p_im", "joint") and bounds[i] is not None]
    if not idx:
        return {}
    rb = [bounds[i]["settle_pim_s"] / max(open_loop[i]["settle_pim_s"], DT) for i in idx]
    sb = [bounds[i]["settle_pim_s"] for i in idx]
    r2 = [bounds[i]["settle_both_s"] / max(open_loop[i]["settle_pim_s"], DT) for i in idx]
    out = {"settle_ratio_pim_bound_median": float(np.median(rb)), "settle_ratio_pim_bound_max": float(np.max(rb)),
           "settle_ratio_both_bound_median": float(np.median(r2)), "settle_ratio_both_bound_max": float(np.max(r2)),
           "settle_pim_bound_s_median": float(np.median(sb)), "settle_pim_bound_s_max": float(np.max(sb)),
           "bound_cases": len(idx),
           "bound_goal_reachable": {"settle_ratio_pim_median": bool(np.median(rb) <= GOALS["settle_ratio_pim_median"]),
                                    "settle_ratio_pim_max": bool(np.max(rb) <= GOALS["settle_ratio_pim_max"])}}
    if mpc_rows is not None:
        out["settle_ratio_pim_mpc_over_bound_median"] = float(np.median(
            [mpc_rows[i]["mpc"]["settle_pim_s"] / max(bounds[i]["settle_pim_s"], DT) for i in idx]))
    return out


def overshoot(case: dict[str, Any], P: np.ndarray, C: np.ndarray) -> dict[str, Any]:
    """Return the overshoot metrics of one run (``P``, ``C``: p_im [kPa] and chi samples).

    ``overshoot_pim_kpa`` / ``overshoot_chi``: the largest excursion beyond the target in the step's
    direction (absolute units; 0 for an output the case does not step).  ``overshoot_pct``: the larger of
    these in % of the output's step, over the outputs whose step is at least the settling band's floor
    (1 kPa, 0.005); NaN when neither is (e.g. a quarter-size joint step whose chi step is 0.0009).  A step
    below the floor is treated as a held output by the settling time (its band is the floor), and its
    excursions are judged there: in % of a step smaller than the band a few thousandths of chi read as
    hundreds of percent (656 % for the open-loop actuator step of that case).
    """
    dp, dc = case["p1"] - case["p0"], case["chi1"] - case["chi0"]
    op = max(0.0, float(np.max((P - case["p1"]) * np.sign(dp)))) if case["kind"] in ("p_im", "joint") else 0.0
    oc = max(0.0, float(np.max((C - case["chi1"]) * np.sign(dc)))) if case["kind"] in ("chi", "joint") else 0.0
    pct = []
    if case["kind"] in ("p_im", "joint") and abs(dp) >= FLOOR_PIM_KPA:
        pct.append(op / abs(dp) * 100.0)
    if case["kind"] in ("chi", "joint") and abs(dc) >= FLOOR_CHI:
        pct.append(oc / abs(dc) * 100.0)
    return {"overshoot_pct": max(pct) if pct else float("nan"), "overshoot_pim_kpa": op, "overshoot_chi": oc}


def _finite_max(v) -> float:
    v = [x for x in v if np.isfinite(x)]
    return float(max(v)) if v else float("nan")


#: the timed phases of an airpath step (``ControlStep.timings``, disjoint); "other" is the rest of its total
PHASES = ("target", "prepare", "linearize", "update", "solve")


def _phase_medians(phases: list[dict[str, float]]) -> dict[str, float]:
    """Return the median per phase over all steps [ms].

    Also ``other`` (the step's time outside the phases), ``model`` (the compiled model evaluations within them)
    and ``compiled`` (those plus the QP solve).
    """
    T = np.array([[p.get(k, 0.0) for k in PHASES] + [p.get("total", 0.0), p.get("model", 0.0)] for p in phases]) * 1e3
    if not T.size:
        return {}
    n = len(PHASES)
    out = {k: float(np.median(T[:, i])) for i, k in enumerate(PHASES)}
    out["other"] = float(np.median(T[:, n] - T[:, :n].sum(axis=1)))
    out["model"] = float(np.median(T[:, n + 1]))
    out["compiled"] = float(np.median(T[:, n + 1] + T[:, PHASES.index("solve")]))
    return out


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Summary over the cases (``rows``: case + ``mpc`` and ``open_loop`` metrics)."""
    ratio = [r["mpc"]["settle_pim_s"] / max(r["open_loop"]["settle_pim_s"], DT) for r in rows
             if r["kind"] in ("p_im", "joint")]
    wall = np.concatenate([r["mpc"]["_wall"] for r in rows]) * 1e3
    cpu = np.concatenate([r["mpc"]["_cpu"] for r in rows]) * 1e3
    s: dict[str, Any] = {"settle_ratio_pim_median": float(np.median(ratio)) if ratio else float("nan"),
         "settle_ratio_pim_max": _finite_max(ratio),
         "settle_chi_s_max": _finite_max(r["mpc"]["settle_chi_s"] for r in rows),
         "settle_chi_s_median": float(np.median([r["mpc"]["settle_chi_s"] for r in rows])),
         "settle_pim_s_median": float(np.median([r["mpc"]["settle_pim_s"] for r in rows])),
         "settle_pim_open_loop_s_median": float(np.median([r["open_loop"]["settle_pim_s"] for r in rows])),
         "overshoot_pct_max": _finite_max(r["mpc"]["overshoot_pct"] for r in rows),
         "overshoot_pct_median": float(np.nanmedian([r["mpc"]["overshoot_pct"] for r in rows])),
         "overshoot_cases_below_floor": int(sum(not np.isfinite(r["mpc"]["overshoot_pct"]) for r in rows)),
         "steady_error_pim_kpa_max": _finite_max(r["mpc"]["steady_error_pim_kpa"] for r in rows),
         "steady_error_chi_max": _finite_max(r["mpc"]["steady_error_chi"] for r in rows),
         "step_ms_p50": float(np.percentile(wall, 50)), "step_ms_p99": float(np.percentile(wall, 99)),
         "step_cpu_ms_p50": float(np.percentile(cpu, 50)), "step_cpu_ms_p99": float(np.percentile(cpu, 99)),
         "fallbacks": int(sum(r["mpc"]["fallbacks"] for r in rows)), "n_cases": len(rows),
         "step_phase_ms_p50": _phase_medians([p for r in rows for p in r["mpc"]["_phases"]])}
    s["goals"] = {k: {"goal": g, "value": s[k], "met": bool(s[k] <= g)} for k, g in GOALS.items()}
    return s


def run_steps(cases, make_ctrl, T: float, open_loop: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Simulate every case with one controller from ``make_ctrl()``; return the rows :func:`summarize` takes.

    Each case runs ``T`` simulated seconds with a fresh controller (``mpc``) and as the open-loop step
    (``open_loop``, computed unless given).  Fresh, not reset: a reset airpath MPC keeps its QP backend's
    workspace and warm start (:meth:`lmpc.LinearizedMPC.reset` forgets the plan and the Jacobians only), and
    with OSQP's loose tolerance the result of a case then depended on the case run before it (1400 rpm /
    187.5 mg, joint step up: steady p_im error 9.50 kPa after the previous case, 1.53 kPa fresh).

    A case whose closed loop or open-loop step has not settled (p_im or chi) before the steady-error window
    runs again, both, over ``EXTEND_FACTOR * T``; the longer open-loop run replaces ``open_loop[i]`` (for the
    next controller on the same cases).
    """
    rows = []
    for i, c in enumerate(cases):
        ol = open_loop[i] if open_loop is not None else run_case(c, None, T=T)
        mpc = run_case(c, make_ctrl(), T=T)
        if _unsettled(mpc) or _unsettled(ol):
            T_ext = EXTEND_FACTOR * T
            mpc = run_case(c, make_ctrl(), T=T_ext)
            if ol["T_s"] < T_ext:
                ol = run_case(c, None, T=T_ext)
                if open_loop is not None:
                    open_loop[i] = ol
        rows.append({**c, "mpc": mpc, "open_loop": ol})
    return rows


def _unsettled(res: dict[str, Any]) -> bool:
    """Return whether a run of :func:`run_case` settles (p_im or chi) only within its steady-error window, or never."""
    return max(res["settle_pim_s"], res["settle_chi_s"]) > res["T_s"] - STEADY_WINDOW_S


#: the weight study: named variants (``weights`` update AirpathWeights.long_horizon(); preset "default" = AirpathMPC())
STUDY_WEIGHTS: dict[str, dict[str, Any]] = {
    "long horizon (q_pim 0.25, s_u 1e-2, s_fb 1e-3, FB tracks FF prediction)": {},
    "long, s_u 1e-3": {"weights": {"s_u": (1e-3, 1e-3)}},
    "long, s_u 1e-3, s_fb 0": {"weights": {"s_u": (1e-3, 1e-3), "s_fb": (0.0, 0.0)}},
    "long, s_u 1e-3, FB mixed (chi from its set-point)": {"weights": {"s_u": (1e-3, 1e-3)}, "fb_reference": "mixed"},
    "long, s_u 1e-3, q_pim 1": {"weights": {"s_u": (1e-3, 1e-3), "q_pim": 1.0}},
    "long, s_u 1e-3, no time weighting": {"weights": {"s_u": (1e-3, 1e-3)}, "ff_time_weighting": False},
    "default (0.2 s uniform)": {"preset": "default"},
}
#: the operating points of the weight study (a subset of the bench's grid: low/high speed, low/high load)
STUDY_POINTS = {"speeds": (800.0, 1400.0), "fractions": (0.25, 0.75)}


def controller_factory(kw: dict[str, Any]):
    """Return a factory of airpath controllers for :func:`run_steps`.

    ``preset`` "long" (the 1-s horizon, :meth:`AirpathMPC.long_horizon`, the default), "fast"
    (:meth:`AirpathMPC.fast_tracking`) or "default" (``AirpathMPC()``), ``weights`` updating that preset's
    weights, other keywords passed on (over the preset's).
    """
    from ..control.airpath import AirpathWeights, make_airpath, preset_weights

    kw = dict(kw)
    wk = kw.pop("weights", {})
    preset = kw.pop("preset", "long")
    names = {"long": "long", "fast": "fast", "default": "paper"}
    if preset not in names:
        raise ConfigurationError(f"preset must be one of {sorted(names)}, got {preset!r}")
    w = AirpathWeights(**{**preset_weights(names[preset]).to_dict(), **wk})
    return lambda: make_airpath(names[preset], weights=w, **kw)


def weight_study(cases, T: float, variants: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Return the summary of :func:`summarize` for each variant of :data:`STUDY_WEIGHTS` on the same cases."""
    variants = variants or STUDY_WEIGHTS
    ol = [run_case(c, None, T=T) for c in cases]
    out = []
    for name, kw in variants.items():
        s = summarize(run_steps(cases, controller_factory(kw), T, ol))
        out.append({"variant": name, "goals_met": sum(g["met"] for k, g in s["goals"].items() if k != "step_ms_p50"),
                    **{k: s[k] for k in ("settle_ratio_pim_median", "settle_ratio_pim_max", "settle_chi_s_max",
                                         "settle_chi_s_median", "overshoot_pct_max", "steady_error_pim_kpa_max",
                                         "steady_error_chi_max", "step_ms_p50", "step_cpu_ms_p50", "fallbacks",
                                         "n_cases")}})
    return out


def study_choice(study: list[dict[str, Any]]) -> str:
    """Return the variant meeting most control goals, then the fastest settling one.

    Goals: all but the step time (measured apart); ties go to the lowest median p_im settling ratio, then
    the lowest chi settling maximum (informative; the shipped choice and its reasons are in docs/airpath.md).
    """
    return min(study, key=lambda r: (-r["goals_met"], r["settle_ratio_pim_median"], r["settle_chi_s_max"]))["variant"]


def study_table(study: list[dict[str, Any]]) -> str:
    """Return the weight study as a Markdown table."""
    hdr = ("| variant | goals met (of 6) | p_im settle ratio median / max | chi settle median / max [s] | "
           "overshoot max [%] | steady err p_im [kPa] / chi | step CPU p50 [ms] |\n"
           "|---|---|---|---|---|---|---|\n")
    return hdr + "".join(
        f"| {r['variant']} | {r['goals_met']} | {r['settle_ratio_pim_median']:.2f} / {r['settle_ratio_pim_max']:.2f} | "
        f"{r['settle_chi_s_median']:.2f} / {r['settle_chi_s_max']:.2f} | {r['overshoot_pct_max']:.0f} | "
        f"{r['steady_error_pim_kpa_max']:.2f} / {r['steady_error_chi_max']:.4f} | {r['step_cpu_ms_p50']:.2f} |\n"
        for r in study)
