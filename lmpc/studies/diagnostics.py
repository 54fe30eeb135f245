r"""Model diagnostics a user needs when bringing an engine.

Does the plant emission model (the FNN) and the control model (the RNN) respond to the levers the way
the truth does?

All functions return plain dicts (JSON-ready; arrays only where named so) with the goal and ``pass``.
The "truth" is EM-1 (:class:`lmpc.engine.emissions.EM1`, the generator of the dyno data, **ASSUMED**); with
real data pass any head with EM-1's interface, or use the FNN/measurement comparisons instead.

* :func:`fnn_sign_agreement` -- steady states of the plant on an **off-map actuator grid** (EGR and VGT moved
  around the calibration maps at operating points the training design never hit exactly); finite
  differences of NOx and soot between grid neighbours along EGR and along VGT, FNN against EM-1 on the same
  steady-state signals.  Goal: the signs agree for >= 90 % of the moves whose EM-1 response is above a
  small tolerance.
* :func:`nox_egr_sensitivity` -- :math:`d \ln \mathrm{NOx} / d\chi_{egr}` of a head on steady states at load
  (the EGR valve shut further from the map); it sizes the NOx cost of an EGR shortfall (the reproduce report's
  airpath line).
* :func:`closed_loop_trace` -- the plant states and outputs along a closed loop (default: the baseline
  hierarchy, map supervisor + airpath MPC, over the whole WHTC), for the two measurements below.
* :func:`fnn_soot_by_lambda` -- the FNN's and EM-1's mean soot on the same plant signals, per
  :math:`\lambda_O` band.  Goal: the ratio FNN/EM-1 within 1 +- 0.15 in every band.
* :func:`fnn_fuel_sign_agreement_rich` -- at every fuelled sample with :math:`\lambda_O < 1.5`, the plant
  outputs at the same gas state with the fuel cut by ``rel_step``; the soot responses of FNN and EM-1 must have
  the same sign at >= 90 % of the samples.
* :func:`rnn_sign_agreement` -- the sign test of ``docs/models.md``: each EMPC lever (fuel factor, chi_egr and
  p_im set-point offsets) held over WHTC excerpts with the plant (engine + FNN head) and a given airpath
  controller, against the free-running RNN fed the same run's inputs.  Goal: the change in mean soot (and
  NOx) against the map-target run has the same sign for >= 90 % of the lever/excerpt pairs.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["OFFMAP_POINTS", "OFFMAP_EGR_OFFSETS", "OFFMAP_VGT_OFFSETS", "LAMBDA_BANDS", "RNN_LEVERS",
           "RNN_EXCERPTS", "fnn_sign_agreement", "closed_loop_trace", "fnn_soot_by_lambda",
           "fnn_fuel_sign_agreement_rich", "rnn_sign_runs", "rnn_sign_agreement", "finite_difference_signs",
           "airpath_lag_study", "LAG_TAUS_P_IM", "LAG_TAUS_CHI", "LOAD_POINTS", "nox_egr_sensitivity"]

#: operating points (speed rpm, fuel mg/stroke) of the off-map grid
OFFMAP_POINTS: tuple[tuple[float, float], ...] = ((1000.0, 60.0), (1200.0, 100.0), (1400.0, 150.0),
                                                  (1600.0, 80.0), (1800.0, 120.0), (900.0, 140.0))
#: EGR offsets from the map [%] (the issue's -30 ... +5 %)
OFFMAP_EGR_OFFSETS: tuple[float, ...] = (-30.0, -20.0, -10.0, 0.0, 5.0)
#: VGT offsets from the map [%] (the issue's -10 ... +30 %)
OFFMAP_VGT_OFFSETS: tuple[float, ...] = (-10.0, 0.0, 10.0, 20.0, 30.0)
#: operating points at load (speed rpm, fuel mg/stroke) of :func:`nox_egr_sensitivity`
LOAD_POINTS: tuple[tuple[float, float], ...] = ((1000.0, 120.0), (1200.0, 150.0), (1400.0, 180.0), (1600.0, 120.0),
                                                (1000.0, 200.0), (1800.0, 150.0), (1200.0, 200.0))
#: lambda_O bands of the closed-loop soot comparison
LAMBDA_BANDS: tuple[tuple[float, float], ...] = ((0.0, 1.2), (1.2, 1.4), (1.4, 1.6), (1.6, 2.0), (2.0, math.inf))
#: the EMPC's levers held by the RNN sign test: (name, p_im offset kPa, chi offset, fuel factor)
RNN_LEVERS: tuple[tuple[str, float, float, float], ...] = (
    ("fuel 0.9", 0.0, 0.0, 0.9), ("chi -0.1", 0.0, -0.1, 1.0), ("chi +0.1", 0.0, 0.1, 1.0),
    ("p_im +30", 30.0, 0.0, 1.0), ("p_im -30", -30.0, 0.0, 1.0))
#: WHTC excerpts (start s, duration s) of the RNN sign test
RNN_EXCERPTS: tuple[tuple[float, float], ...] = ((600.0, 100.0), (1335.0, 120.0), (1000.0, 100.0))


def _truth(truth):
    if truth is None:
        from ..engine.emissions import EM1

        return EM1()
    return truth


def _heads(fnn, truth, signals: Mapping[str, Any]) -> tuple[dict, dict]:
    from ..engine.hifi import evaluate_head

    return evaluate_head(fnn, signals), evaluate_head(_truth(truth), signals)


def _map_actuators(maps, n_e: float, w: float) -> tuple[float, float]:
    """Return the calibration maps' (EGR, VGT) positions [%] at ``(n_e, w)`` (``maps`` None: the default maps)."""
    if maps is None:
        from ..engine.calibration import default_maps

        maps = default_maps()
    e, v = (float(np.asarray(a, dtype=float).reshape(-1)[0]) for a in maps.actuators(n_e, w))
    return e, v


def _steady_signals(n_e: float, w: float, egr: float, vgt: float, x0=None):
    """Return the plant's steady state at fixed actuators and its outputs as 1-element arrays (the heads' input).

    None when the steady state does not converge.
    """
    from ..engine.steady import steady_state

    ss = steady_state(float(n_e), float(w), float(egr), float(vgt), x0=x0, raise_on_failure=False)
    if not ss.converged:
        return None
    return ss, {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in ss.outputs.items()}


def finite_difference_signs(ref: np.ndarray, model: np.ndarray, tol: float) -> dict[str, Any]:
    """Sign agreement of two sets of finite differences: counted where ``|ref| > tol``.

    Returns ``{"n", "agree", "fraction", "skipped"}`` (``fraction`` NaN when no difference is counted).
    """
    ref = np.asarray(ref, dtype=float).ravel()
    model = np.asarray(model, dtype=float).ravel()
    if ref.shape != model.shape:
        raise ConfigurationError(f"finite_difference_signs: shapes differ, {ref.shape} vs {model.shape}")
    if not (np.isfinite(tol) and tol >= 0):
        raise ConfigurationError(f"finite_difference_signs: tol must be >= 0, got {tol!r}")
    m = np.abs(ref) > tol
    agree = int(np.sum(np.sign(ref[m]) == np.sign(model[m])))
    n = int(m.sum())
    return {"n": n, "agree": agree, "fraction": agree / n if n else float("nan"), "skipped": int(ref.size - n)}


# ---------------------------------------------------------------------------------------------------------
# FNN vs EM-1 on an off-map actuator grid
# ---------------------------------------------------------------------------------------------------------
def fnn_sign_agreement(fnn, *, points: Sequence[tuple[float, float]] = OFFMAP_POINTS,
                       egr_offsets: Sequence[float] = OFFMAP_EGR_OFFSETS,
                       vgt_offsets: Sequence[float] = OFFMAP_VGT_OFFSETS, maps=None, truth=None,
                       tol_nox_ppm: float = 1.0, tol_soot_pct: float = 0.02, goal: float = 0.90,
                       details: bool = False) -> dict[str, Any]:
    """FNN vs EM-1 finite-difference sign agreement on steady states of an off-map actuator grid.

    At every operating point ``(n_e, w_inj)`` the actuators are set to the calibration maps plus every
    combination of ``egr_offsets`` x ``vgt_offsets`` (clipped to EGR [0, 100] %, VGT [20, 100] %); at each
    grid node the plant's steady state is solved (:func:`lmpc.engine.steady.steady_state`) and both heads are
    evaluated on its outputs.  Differences between neighbours along EGR (fixed VGT) and along VGT (fixed
    EGR), for NOx and soot, are compared in sign where EM-1's difference exceeds ``tol_nox_ppm`` /
    ``tol_soot_pct``.

    Returns
    -------
    dict
        ``fraction`` (all counted moves), ``egr``, ``vgt``, ``nox``, ``soot`` (each ``{"n", "agree",
        "fraction", "skipped"}``), ``n_points``, ``nonconverged``, ``goal``, ``pass``; with ``details`` also
        ``grid`` (per point: offsets, actuators, FNN and EM-1 NOx/soot arrays).
    """
    de = np.asarray(egr_offsets, dtype=float)
    dv = np.asarray(vgt_offsets, dtype=float)
    if de.size < 2 or dv.size < 2:
        raise ConfigurationError("fnn_sign_agreement: egr_offsets and vgt_offsets need at least 2 values each")
    if len(points) == 0:
        raise ConfigurationError("fnn_sign_agreement: points is empty")
    diffs: dict[tuple[str, str], list[tuple[np.ndarray, np.ndarray]]] = {}
    grid_out = []
    nonconv = 0
    for n_e, w in points:
        e0, v0 = _map_actuators(maps, n_e, w)
        E = np.clip(e0 + de, 0.0, 100.0)
        V = np.clip(v0 + dv, 20.0, 100.0)
        F = np.full((de.size, dv.size, 2), np.nan)
        T = np.full((de.size, dv.size, 2), np.nan)
        prev = None
        for i in range(de.size):
            for j in range(dv.size):
                got = _steady_signals(n_e, w, E[i], V[j], x0=prev)
                if got is None:
                    nonconv += 1
                    continue
                prev = got[0].x
                f, t = _heads(fnn, truth, got[1])
                F[i, j] = (f["nox_ppm"][0], f["soot_pct"][0])
                T[i, j] = (t["nox_ppm"][0], t["soot_pct"][0])
        for lever, axis in (("egr", 0), ("vgt", 1)):
            dF, dT = np.diff(F, axis=axis), np.diff(T, axis=axis)
            ok = np.all(np.isfinite(dF) & np.isfinite(dT), axis=-1)
            for k, name in enumerate(("nox", "soot")):
                diffs.setdefault((lever, name), []).append((dT[..., k][ok], dF[..., k][ok]))
        if details:
            grid_out.append({"n_e": float(n_e), "w_inj": float(w), "egr_map": e0, "vgt_map": v0,
                             "egr": E.tolist(), "vgt": V.tolist(), "fnn_nox_ppm": F[..., 0].tolist(),
                             "em1_nox_ppm": T[..., 0].tolist(), "fnn_soot_pct": F[..., 1].tolist(),
                             "em1_soot_pct": T[..., 1].tolist()})
    tol = {"nox": float(tol_nox_ppm), "soot": float(tol_soot_pct)}

    def agg(keys) -> dict[str, Any]:
        n = agree = skipped = 0
        for key in keys:
            for dT, dF in diffs.get(key, []):
                r = finite_difference_signs(dT, dF, tol[key[1]])
                n, agree, skipped = n + r["n"], agree + r["agree"], skipped + r["skipped"]
        return {"n": n, "agree": agree, "fraction": agree / n if n else float("nan"), "skipped": skipped}

    keys = list(diffs)
    out: dict[str, Any] = {
        "egr": agg([k for k in keys if k[0] == "egr"]), "vgt": agg([k for k in keys if k[0] == "vgt"]),
        "nox": agg([k for k in keys if k[1] == "nox"]), "soot": agg([k for k in keys if k[1] == "soot"]),
    }
    for key in keys:
        out[f"{key[0]}_{key[1]}"] = agg([key])
    total = agg(keys)
    out.update(fraction=total["fraction"], n=total["n"], n_points=len(points), nonconverged=nonconv,
               egr_offsets=de.tolist(), vgt_offsets=dv.tolist(), tol_nox_ppm=tol["nox"], tol_soot_pct=tol["soot"],
               goal=goal, **{"pass": bool(total["n"] > 0 and total["fraction"] >= goal)})
    if details:
        out["grid"] = grid_out
    return out


def nox_egr_sensitivity(head, *, points: Sequence[tuple[float, float]] = LOAD_POINTS, egr_step: float = 20.0,
                        min_dchi: float = 0.005, maps=None) -> dict[str, Any]:
    r"""Return the NOx response of an emission head to the EGR rate, :math:`d \ln \mathrm{NOx} / d\chi_{egr}`, at load.

    At every operating point the plant's steady states with the actuators on the calibration maps and with
    the EGR valve ``egr_step`` % further shut are solved; the head (the FNN, or EM-1) is evaluated on both.
    Points where the valve move changes :math:`\chi_{egr}` by less than ``min_dchi`` (a saturated valve) or a
    steady state does not converge are skipped.

    Returns ``{"points": [{n_e, w_inj, chi, chi_shut, nox_ppm, nox_shut_ppm, dlnnox_dchi}], "median",
    "min", "max", "n"}``.
    """
    from ..engine.hifi import evaluate_head

    if not (np.isfinite(egr_step) and egr_step > 0):
        raise ConfigurationError(f"nox_egr_sensitivity: egr_step must be > 0, got {egr_step!r}")
    rows = []
    for n_e, w in points:
        e0, v0 = _map_actuators(maps, n_e, w)
        ev = []
        for e in (e0, max(e0 - egr_step, 0.0)):
            got = _steady_signals(n_e, w, e, v0)
            if got is None:
                break
            sig = got[1]
            ev.append((float(sig["chi_egr"][0]), float(evaluate_head(head, sig)["nox_ppm"][0])))
        if len(ev) < 2 or abs(ev[0][0] - ev[1][0]) < min_dchi or min(ev[0][1], ev[1][1]) <= 0:
            continue
        (c0, x0), (c1, x1) = ev
        rows.append({"n_e": float(n_e), "w_inj": float(w), "chi": c0, "chi_shut": c1, "nox_ppm": x0,
                     "nox_shut_ppm": x1, "dlnnox_dchi": (math.log(x0) - math.log(x1)) / (c0 - c1)})
    k = np.array([r["dlnnox_dchi"] for r in rows]) if rows else np.array([np.nan])
    return {"points": rows, "n": len(rows), "median": float(np.median(k)), "min": float(k.min()),
            "max": float(k.max())}


# ---------------------------------------------------------------------------------------------------------
# closed-loop trace and the two rich-combustion checks
# ---------------------------------------------------------------------------------------------------------
def closed_loop_trace(cycle: Any = "whtc", *, airpath=None, supervisor=None, plant=None, t_start: float | None = None,
                      duration: float | None = None, log_dt: float = 0.1, smoke_limiter: bool = False,
                      envelope: Any = "default", progress: bool = False) -> dict[str, Any]:
    """Simulate the plant states and outputs along a closed loop.

    The loop is :class:`lmpc.sim.loop.LoopCore`, the tick logic of :func:`lmpc.sim.loop.run_closed_loop`;
    default the baseline: map supervisor + the closed loops' airpath (:func:`lmpc.control.airpath.make_airpath`),
    the plant :class:`lmpc.engine.plant.EnginePlant`, no smoke limiter, the whole cycle.

    Returns ``{"t", "x" (T, 8), "signals" (dict of the plant outputs, arrays (T,)), "config"}``; ``x`` and
    ``signals`` are taken at the same instants, so ``lmpc.engine.plant.batch_outputs(x, u)`` with
    ``u = [u_delta, u_egr, u_vgt, n_e]`` from ``signals`` reproduces ``signals``.
    """
    from ..engine.model import OUTPUT_NAMES
    from ..sim.loop import LoopCore

    if isinstance(cycle, str):
        from ..cycles import load_cycle

        cycle = load_cycle(cycle)
    core = LoopCore(cycle, airpath, supervisor=supervisor, plant=plant, emissions=None, envelope=envelope,
                    smoke_limiter=smoke_limiter, log_dt=log_dt, t_start=t_start, duration=duration)
    plant = core.plant
    X, Y, T = [], [], []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=core.n_steps, desc="closed-loop trace", leave=False, mininterval=1.0)
    for i in range(core.n_steps + 1):
        if core.is_supervisor_tick(i):
            core.run_supervisor(i)
        if i % core.n_log == 0:
            X.append(np.array(plant.x, dtype=float))
            Y.append(np.array(plant.output_vector(), dtype=float))
            T.append(core.time(i))
        core.tick(i)
        if bar is not None and i % 2000 == 0:
            bar.update(min(2000, core.n_steps - bar.n))
    if bar is not None:
        bar.close()
    Ya = np.asarray(Y)
    return {"t": np.asarray(T), "x": np.asarray(X), "signals": {n: Ya[:, k].copy() for k, n in enumerate(OUTPUT_NAMES)},
            "config": {"cycle": getattr(cycle, "name", "cycle"), "t_start": core.t0, "duration": core.n_steps * core.dt_plant,
                       "log_dt": log_dt, "smoke_limiter": bool(smoke_limiter),
                       "airpath": type(core.airpath).__name__, "supervisor": type(core.supervisor).__name__}}


def _fuelled(signals: Mapping[str, Any], min_fuel_mg: float) -> np.ndarray:
    return np.asarray(signals["u_delta"], dtype=float) > min_fuel_mg


def fnn_soot_by_lambda(fnn, signals: Mapping[str, Any], *, bands: Sequence[tuple[float, float]] = LAMBDA_BANDS,
                       truth=None, min_fuel_mg: float = 5.0, tolerance: float = 0.15,
                       min_samples: int = 1) -> dict[str, Any]:
    r"""FNN and EM-1 mean soot on the same plant signals, per :math:`\lambda_O` band (fuelled samples only).

    ``signals``: plant outputs (names of :data:`lmpc.engine.model.OUTPUT_NAMES`, arrays), e.g.
    ``closed_loop_trace(...)["signals"]``.  A band passes when ``|FNN mean / EM-1 mean - 1| <= tolerance``;
    bands with fewer than ``min_samples`` samples are reported and not judged.

    Returns
    -------
    dict
        ``bands``: list of ``{"band", "n", "share", "fnn_mean", "em1_mean", "ratio", "fnn_max", "em1_max",
        "pass"}``; ``ratio_by_band`` (band label -> ratio); ``worst_ratio_error``; ``tolerance``; ``pass``.
    """
    lam = np.asarray(signals["lambda_O"], dtype=float)
    fu = _fuelled(signals, min_fuel_mg)
    if not fu.any():
        raise ConfigurationError(f"fnn_soot_by_lambda: no fuelled samples (u_delta > {min_fuel_mg} mg)")
    f, t = _heads(fnn, truth, signals)
    fs, ts = np.clip(f["soot_pct"], 0.0, None), np.clip(t["soot_pct"], 0.0, None)
    rows, ratios, worst = [], {}, 0.0
    judged = []
    for lo, hi in bands:
        m = fu & (lam >= lo) & (lam < hi)
        label = f"{lo:g}-{hi:g}" if math.isfinite(hi) else f">={lo:g}"
        n = int(m.sum())
        row: dict[str, Any] = {"band": label, "lo": float(lo), "hi": float(hi), "n": n, "share": n / int(fu.sum())}
        if n:
            fm, tm = float(fs[m].mean()), float(ts[m].mean())
            ratio = fm / tm if tm > 0 else float("nan")
            row.update(fnn_mean=fm, em1_mean=tm, ratio=ratio, fnn_max=float(fs[m].max()), em1_max=float(ts[m].max()))
            ratios[label] = ratio
            if n >= min_samples:
                ok = bool(math.isfinite(ratio) and abs(ratio - 1.0) <= tolerance)
                row["pass"] = ok
                judged.append(ok)
                if math.isfinite(ratio):
                    worst = max(worst, abs(ratio - 1.0))
        rows.append(row)
    return {"bands": rows, "ratio_by_band": ratios, "worst_ratio_error": worst, "tolerance": tolerance,
            "fuelled_samples": int(fu.sum()), "pass": bool(judged and all(judged))}


def fnn_fuel_sign_agreement_rich(fnn, x, signals: Mapping[str, Any], *, lambda_max: float = 1.5,
                                 rel_step: float = 0.1, truth=None, min_fuel_mg: float = 5.0, tol_soot_pct: float = 0.0,
                                 goal: float = 0.90, params=None) -> dict[str, Any]:
    r"""Sign of the soot response to a fuel cut, FNN vs EM-1, at the rich samples of a trace.

    At every fuelled sample with :math:`\lambda_O <` ``lambda_max`` the plant outputs are re-evaluated at the
    same state ``x`` (gas, turbo and actuator states: the air is what it is at that instant) with the fuel
    ``u_delta (1 - rel_step)`` (:func:`lmpc.engine.plant.batch_outputs`); both heads are evaluated on the
    nominal and on the cut outputs.  Agreement: ``sign(FNN change) == sign(EM-1 change)`` where
    ``|EM-1 change| > tol_soot_pct``.

    Returns
    -------
    dict
        ``fraction``, ``n``, ``agree``, ``skipped``, ``rich_samples``, ``em1_mean_change_pct``,
        ``fnn_mean_change_pct``, ``lambda_max``, ``rel_step``, ``goal``, ``pass``.
    """
    from ..engine.params import DEFAULT_PARAMS
    from ..engine.plant import batch_outputs

    if not 0.0 < rel_step < 1.0:
        raise ConfigurationError(f"fnn_fuel_sign_agreement_rich: rel_step must be in (0, 1), got {rel_step!r}")
    x = np.asarray(x, dtype=float)
    lam = np.asarray(signals["lambda_O"], dtype=float)
    if x.ndim != 2 or x.shape[0] != lam.size:
        raise ConfigurationError(f"fnn_fuel_sign_agreement_rich: x must be (T, 8) with T = {lam.size} samples, "
                                 f"got {x.shape}")
    m = _fuelled(signals, min_fuel_mg) & (lam < lambda_max)
    idx = np.flatnonzero(m)
    base = {"lambda_max": lambda_max, "rel_step": rel_step, "goal": goal, "rich_samples": int(idx.size)}
    if idx.size == 0:
        return {**base, "fraction": float("nan"), "n": 0, "agree": 0, "skipped": 0, "pass": False}
    u = np.column_stack([np.asarray(signals[k], dtype=float)[idx] for k in ("u_delta", "u_egr", "u_vgt", "n_e")])
    p = params if params is not None else DEFAULT_PARAMS
    y0 = batch_outputs(x[idx], u, p)
    u1 = u.copy()
    u1[:, 0] *= (1.0 - rel_step)
    y1 = batch_outputs(x[idx], u1, p)
    f0, t0 = _heads(fnn, truth, y0)
    f1, t1 = _heads(fnn, truth, y1)
    dT = np.clip(t1["soot_pct"], 0, None) - np.clip(t0["soot_pct"], 0, None)
    dF = np.clip(f1["soot_pct"], 0, None) - np.clip(f0["soot_pct"], 0, None)
    r = finite_difference_signs(dT, dF, tol_soot_pct)
    return {**base, **r, "em1_mean_change_pct": float(dT.mean()), "fnn_mean_change_pct": float(dF.mean()),
            "pass": bool(r["n"] > 0 and r["fraction"] >= goal)}


# ---------------------------------------------------------------------------------------------------------
# RNN sign test: plant + airpath with the levers held, against the free-running RNN
# ---------------------------------------------------------------------------------------------------------
def _rnn_free_run(rnn, x0: np.ndarray, V: np.ndarray) -> np.ndarray:
    X = np.empty((V.shape[0], x0.size))
    X[0] = x0
    for k in range(V.shape[0] - 1):
        X[k + 1] = rnn.forward(X[k:k + 1], V[k:k + 1])[0]
    return X


def _lever_runs_key(t0: float, dur: float, name: str) -> str:
    return f"{t0:g}+{dur:g}:{name}"


def rnn_sign_runs(fnn, airpath_factory: Callable[[], Any] | None, *,
                  excerpts: Sequence[tuple[float, float]] = RNN_EXCERPTS,
                  levers: Sequence[tuple[str, float, float, float]] = RNN_LEVERS, cycle: Any = "whtc", maps=None,
                  progress: bool = False) -> dict[str, Any]:
    """Simulate the plant runs of :func:`rnn_sign_agreement` (they do not depend on the RNN).

    Returns ``{key: DataFrame}`` with ``key = "<t_start>+<duration>:<lever>"`` for the map-target run (lever
    ``"map targets"``) and every lever.
    """
    from ..cycles import load_cycle
    from ..data.generate import simulate_closed_loop
    from ..engine.hifi import HighFidelityPlant

    if maps is None:
        from ..engine.calibration import default_maps

        maps = default_maps()
    cyc = load_cycle(cycle) if isinstance(cycle, str) else cycle
    jobs = [(ex, lev) for ex in excerpts for lev in (("map targets", 0.0, 0.0, 1.0), *levers)]
    it = jobs
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(jobs, desc="RNN sign test: plant runs", leave=False)
    runs: dict[str, Any] = {}
    for (t0, dur), (name, dp, dchi, ff) in it:
        m = (cyc.time >= t0 - 1e-9) & (cyc.time <= t0 + dur + 1e-9)
        if m.sum() < 2:
            raise ConfigurationError(f"rnn_sign_runs: excerpt ({t0}, {dur}) s has fewer than 2 cycle samples")
        tt, nn, ww = cyc.time[m] - cyc.time[m][0], cyc.n_e[m], cyc.w_inj_trg[m]
        K = int(math.floor((tt[-1] - tt[0]) / 0.1 + 1e-9))
        exc = {"dp_im_kpa": np.full(K + 1, dp), "dchi": np.full(K + 1, dchi), "fuel_factor": np.full(K + 1, ff)}
        ap = airpath_factory() if airpath_factory is not None else None
        runs[_lever_runs_key(t0, dur, name)] = simulate_closed_loop(HighFidelityPlant(fnn), tt, nn, ww, maps,
                                                                    excitation=exc, airpath=ap, name=f"{t0:g}")
    return runs


def rnn_sign_agreement(rnn, fnn, airpath_factory: Callable[[], Any] | None, *,
                       excerpts: Sequence[tuple[float, float]] = RNN_EXCERPTS,
                       levers: Sequence[tuple[str, float, float, float]] = RNN_LEVERS, cycle: Any = "whtc",
                       rnn_inputs: str = "setpoints", lags_s: Sequence[float] = (2.0, 0.1),
                       outputs: Sequence[str] = ("soot_pct", "nox_ppm"),
                       warmup_s: float = 0.0, maps=None, goal: float = 0.90, progress: bool = False,
                       runs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run the RNN sign test of ``docs/models.md``, with the airpath controller as an argument.

    For every excerpt ``(t_start, duration)`` of ``cycle`` the plant (engine + ``fnn`` head,
    :class:`lmpc.engine.hifi.HighFidelityPlant`) runs in the hierarchical loop
    (:func:`lmpc.data.generate.simulate_closed_loop`) with a fresh airpath controller from ``airpath_factory()``
    (``None``: the default :func:`lmpc.control.airpath.make_airpath`) tracking the map set-points, once as they are (reference) and once
    per lever with the lever held over the whole excerpt (p_im set-point offset [kPa], chi_egr set-point
    offset, fuel factor).  The RNN runs free from the run's first FNN value, fed per sample
    ``[p_im, chi, N_e, w_inj]`` with p_im/chi the applied **set-points** (``rnn_inputs="setpoints"``, what the EMPC
    feeds it with ``airpath_lag_s=None``), the **measured** plant values (``"measured"``), or the set-points
    through first-order lags with the time constants ``lags_s`` [s] started from the measured values
    (``"lagged"``: what the EMPC's airpath-aware prediction feeds it, :class:`lmpc.models.InputLagModel`).
    For each output the change of the excerpt
    mean against the reference run is compared in sign, plant vs RNN; samples before ``warmup_s`` are left out.

    ``runs`` (from :func:`rnn_sign_runs` with the same excerpts and levers) reuses plant runs made earlier.

    Returns
    -------
    dict
        ``fraction`` (lever/excerpt pairs whose changes agree for every output), ``by_output`` (output ->
        fraction), ``pairs`` (per pair: excerpt, lever, plant and RNN means and changes per output, agree),
        ``rnn_inputs``, ``goal``, ``pass``.
    """
    from ..data.schema import FNN_INPUTS

    if rnn_inputs not in ("setpoints", "measured", "lagged"):
        raise ConfigurationError("rnn_sign_agreement: rnn_inputs must be 'setpoints', 'measured' or 'lagged', got "
                                 f"{rnn_inputs!r}")
    a_lag = 1.0 - np.exp(-0.1 / np.maximum(np.asarray(lags_s, dtype=float), 1e-12))
    if runs is None:
        runs = rnn_sign_runs(fnn, airpath_factory, excerpts=excerpts, levers=levers, cycle=cycle, maps=maps,
                             progress=progress)
    state_names = tuple(getattr(rnn, "state_names", ("nox_ppm", "soot_pct")))
    col = {name: state_names.index(name) for name in outputs}
    pairs = []
    means: dict[tuple, dict[str, tuple[float, float]]] = {}
    for (t0, dur) in excerpts:
        for name in ("map targets", *(lev[0] for lev in levers)):
            key = _lever_runs_key(t0, dur, name)
            if key not in runs:
                raise ConfigurationError(f"rnn_sign_agreement: runs has no plant run {key!r}")
            df = runs[key]
            if rnn_inputs == "measured":
                V = df[["p_im_kpa", "chi_egr", "speed_rpm", "w_inj_mg"]].to_numpy(dtype=float)
            else:
                V = df[["p_im_ref_kpa", "chi_ref", "speed_rpm", "w_inj_mg"]].to_numpy(dtype=float)
            if rnn_inputs == "lagged":          # l_0 = measured, l_{k+1} = l_k + a (set-point_k - l_k)
                sp, lag = V[:, :2].copy(), df[["p_im_kpa", "chi_egr"]].to_numpy(dtype=float)[0]
                for k in range(V.shape[0]):
                    V[k, :2] = lag
                    lag = lag + a_lag * (sp[k] - lag)
            ref = np.clip(np.asarray(fnn.predict(df[list(FNN_INPUTS)].to_numpy(dtype=float)), dtype=float), 0.0, None)
            X = _rnn_free_run(rnn, ref[0], V)
            keep = df["time_s"].to_numpy() >= warmup_s
            plant_out = {"soot_pct": df["soot_pct"].to_numpy(), "nox_ppm": df["nox_ppm"].to_numpy()}
            means[(t0, dur, name)] = {o: (float(plant_out[o][keep].mean()), float(X[keep, col[o]].mean())) for o in outputs}
    agree_all = []
    agree_out: dict[str, list[bool]] = {o: [] for o in outputs}
    for (t0, dur) in excerpts:
        refm = means[(t0, dur, "map targets")]
        for name, *_ in levers:
            lm = means[(t0, dur, name)]
            row: dict[str, Any] = {"excerpt": [t0, dur], "lever": name}
            ok_all = True
            for o in outputs:
                dp_, dr_ = lm[o][0] - refm[o][0], lm[o][1] - refm[o][1]
                ok = bool(np.sign(dp_) == np.sign(dr_))
                row[o] = {"plant_ref": refm[o][0], "plant": lm[o][0], "rnn_ref": refm[o][1], "rnn": lm[o][1],
                          "plant_change": dp_, "rnn_change": dr_, "agree": ok}
                agree_out[o].append(ok)
                ok_all = ok_all and ok
            row["agree"] = ok_all
            agree_all.append(ok_all)
            pairs.append(row)
    frac = float(np.mean(agree_all)) if agree_all else float("nan")
    return {"fraction": frac, "by_output": {o: float(np.mean(v)) for o, v in agree_out.items()}, "pairs": pairs,
            "n_pairs": len(agree_all), "rnn_inputs": rnn_inputs, "goal": goal,
            "pass": bool(agree_all and frac >= goal)}


#: time constants [s] of the airpath lags tried by :func:`airpath_lag_study`
LAG_TAUS_P_IM: tuple[float, ...] = (1.0, 2.0, 3.3, 5.0)
LAG_TAUS_CHI: tuple[float, ...] = (0.05, 0.1, 0.2, 0.5, 1.0)


def airpath_lag_study(rnn, signals: Mapping[str, Any], *, log_dt: float = 0.02, horizon: int = 10,
                      taus_p_im: Sequence[float] = LAG_TAUS_P_IM, taus_chi: Sequence[float] = LAG_TAUS_CHI,
                      stride: int = 2) -> list[dict[str, Any]]:
    r"""How well the EMPC's prediction model predicts the closed loop's emissions over its horizon.

    Along a logged closed loop (``signals``: the loop's columns ``nox_ppm``, ``soot_pct``, ``n_e``,
    ``p_im_ref_kpa``, ``chi_ref``, ``w_inj_mg``, ``p_im_kpa``, ``chi_egr`` every ``log_dt`` s; older spellings
    such as ``w_inj_cmd`` are read as their :mod:`lmpc.signals` names), the RNN is rolled
    out ``horizon`` steps of its sample time from the logged emissions, with the applied set-points and fuel,

    * as the paper does (``tau_p_im = None``): the set-points fed to the RNN directly, and
    * behind first-order airpath lags (:class:`lmpc.models.InputLagModel`) started from the measured
      ``p_im``, ``chi_egr``, for every pair of time constants,

    and compared with the logged emissions.  Returns one row per model: ``tau_p_im``, ``tau_chi`` [s],
    ``nox_mae_ppm``, ``soot_mae_pct`` (mean over the horizon and the start samples, every ``stride``-th
    sample), and the same at the last step (``*_mae_end``).
    """
    from ..models import InputLagModel

    dt = float(getattr(rnn, "dt", 0.1))
    every = int(round(dt / log_dt))
    if every < 1 or abs(every * log_dt - dt) > 1e-9:
        raise ConfigurationError(f"the RNN's sample time {dt} s must be a multiple of log_dt = {log_dt} s")
    from ..signals import canonical

    signals = {canonical(k): v for k, v in signals.items()}
    need = ("nox_ppm", "soot_pct", "n_e", "p_im_ref_kpa", "chi_ref", "w_inj_mg", "p_im_kpa", "chi_egr")
    missing = [k for k in need if k not in signals]
    if missing:
        raise ConfigurationError(f"airpath_lag_study: signals lack {missing} (the closed loop's logged columns)")
    col = {k: np.asarray(signals[k], dtype=float)[::every] for k in need}
    X = np.column_stack([col["nox_ppm"], col["soot_pct"]])
    D = col["n_e"][:, None]
    K = np.arange(0, X.shape[0] - horizon - 1, max(1, int(stride)))
    if K.size == 0:
        raise ConfigurationError(f"airpath_lag_study: the trace is shorter than the horizon ({horizon} steps)")

    def rollout(model, x0):
        x, err = x0, np.zeros((horizon, 2))
        for j in range(horizon):
            k = K + j
            u = np.column_stack([col["p_im_ref_kpa"][k], col["chi_ref"][k], col["w_inj_mg"][k]])
            x = model.step(x, u, D[k])
            err[j] = np.abs(x[:, :2] - X[k + 1]).mean(axis=0)
        return err

    rows = []
    cases = [(None, None)] + [(tp, tc) for tp in taus_p_im for tc in taus_chi]
    for tp, tc in cases:
        if tp is None:
            err = rollout(rnn, X[K])
        else:
            m = InputLagModel(rnn, {0: tp, 1: tc}, dt=dt)
            err = rollout(m, np.column_stack([X[K], col["p_im_kpa"][K], col["chi_egr"][K]]))
        rows.append({"tau_p_im": tp, "tau_chi": tc, "nox_mae_ppm": float(err[:, 0].mean()),
                     "soot_mae_pct": float(err[:, 1].mean()), "nox_mae_end": float(err[-1, 0]),
                     "soot_mae_end": float(err[-1, 1])})
    return rows
