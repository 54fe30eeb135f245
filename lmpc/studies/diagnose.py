r"""``lmpc diagnose``: the checks a user needs when bringing their own engine, each with its goal.

One call runs the four checks of the fidelity issue and puts them side by side:

1. **Airpath steps** (:mod:`lmpc.studies.airpath_steps`): set-point steps to reachable steady states,
   the airpath MPC against the open-loop actuator step; goals on the p_im settling ratio (median <= 0.5, worst
   <= 1.0), chi settling (<= 0.5 s), overshoot (<= 10 %) and steady errors (0.5 kPa, 0.002).
2. **FNN vs truth on an off-map actuator grid** (:func:`~lmpc.studies.diagnostics.fnn_sign_agreement`): sign
   agreement of the finite-difference responses to EGR and VGT moves, >= 90 %.
3. **The plant's emission head along the baseline closed loop** (:func:`~lmpc.studies.diagnostics.closed_loop_trace`,
   :func:`~lmpc.studies.diagnostics.fnn_soot_by_lambda`, :func:`~lmpc.studies.diagnostics.fnn_fuel_sign_agreement_rich`):
   FNN mean soot within 15 % of the truth's in every :math:`\lambda_O` band, and the soot response to a fuel
   cut of the truth's sign at >= 90 % of the samples with :math:`\lambda_O < 1.5`.
4. **The RNN sign test** (:func:`~lmpc.studies.diagnostics.rnn_sign_agreement`): each EMPC lever held over WHTC
   excerpts, plant + airpath against the free-running RNN as the EMPC predicts with it (the set-points through
   the airpath lags of :class:`~lmpc.control.empc.EMPCConfig`), agreeing for >= 90 % of the lever/excerpt pairs.

Next to the checks, the **limits** the data set for them (:mod:`lmpc.studies.model_limits`, measured on the
regenerated training data of the shipped pipeline; for models trained on other data the regenerated rows differ from
theirs, see ``fnn_limits.noise_floor.heldout_max_abs_diff``): the noise floor of the FNN's test targets, the sign
agreements on the moves/pairs the data resolve, and the coverage of the rich band :math:`\lambda_O < 1.2`.

The truth is EM-1 (ASSUMED stand-in for the engine's emissions).  ``quick`` runs a reduced version of every
check (two operating points, the WHTC excerpt 1200-1260 s, one sign-test excerpt) for a smoke test; its
figures are not the goals' figures.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import ConfigurationError

__all__ = ["diagnose", "format_diagnosis", "QUICK_TRACE_S"]

#: the WHTC excerpt of the quick closed-loop checks [s]
QUICK_TRACE_S = (1200.0, 60.0)


def _models(models: str | Path | None):
    from ..nn.artifact import default_model_dir, load_fnn, load_rnn

    if models is None:
        return load_fnn(default_model_dir("fnn")), load_rnn(default_model_dir("rnn"))
    root = Path(models)
    for name in ("fnn", "rnn"):
        if not (root / name / "manifest.json").is_file():
            raise ConfigurationError(f"--models {root}: no {name}/manifest.json there; expected a folder with "
                                     "fnn/ and rnn/ as written by 'lmpc models train'")
    return load_fnn(root / "fnn"), load_rnn(root / "rnn")


def _fnn_limits(fnn, models, quick: bool, signals) -> tuple[dict[str, Any], dict[str, Any]]:
    """Noise floor and rich-band coverage on the regenerated training data (:mod:`lmpc.studies.model_limits`)."""
    from ..data.generate import DynoConfig
    from . import model_limits as lim
    from .models_report import FNN_HELDOUT

    data = lim.training_data(DynoConfig.tiny() if quick else None, clean=not quick)
    heldout = None
    if not quick:
        from ..paths import models_dir

        p = (Path(models) if models is not None else models_dir()) / FNN_HELDOUT
        if p.is_file():
            import pandas as pd

            heldout = pd.read_parquet(p)
    floor = lim.fnn_noise_floor(fnn, data, heldout=heldout)
    return floor, lim.rich_band_coverage(data, fnn=fnn, signals=signals)


def _check(name: str, value: float, goal: str, ok: bool, detail: str = "") -> dict[str, Any]:
    return {"check": name, "value": value, "goal": goal, "pass": bool(ok), "detail": detail}


def diagnose(*, models: str | Path | None = None, cycle: Any = "whtc", quick: bool = False,
             airpath_factory: Callable[[], Any] | None = None, progress: bool = False,
             log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run the four checks of the module docstring and return one JSON-ready dict.

    Parameters
    ----------
    models : path, optional
        A folder with ``fnn/`` and ``rnn/`` (``lmpc models train --out``); default the shipped models.
    cycle : str or DriveCycle
        The cycle of the closed-loop checks (default the WHTC; ``quick`` takes its 1200-1260 s excerpt).
    quick : bool
        A reduced run of every check (a smoke test, minutes instead of tens of minutes).
    airpath_factory : callable, optional
        Makes the airpath controller of the closed loops (default :func:`lmpc.control.airpath.make_airpath`).

    Returns
    -------
    dict
        The issue's keys ``fnn_sign_agreement``, ``rnn_sign_agreement``, ``settle_ratio_pim_median``,
        ``fnn_soot_ratio_by_lambda`` (band -> FNN mean / EM-1 mean), ``fnn_fuel_sign_agreement_rich``; the
        full results of each check under ``airpath``, ``fnn_grid``, ``fnn_closed_loop``, ``rnn``; the limits
        ``fnn_noise_floor_mae`` and ``fnn_mae_vs_truth`` (``<output>_<kind>`` -> MAE), ``fnn_sign_agreement_informative``,
        ``rnn_sign_agreement_informative``, ``rnn_sign_agreement_informative_odd``, ``fnn_rich_band_coverage``
        (details under ``fnn_limits``,
        ``fnn_sign_informative``, ``rnn_sign_informative``); ``checks``
        (one row per goal with ``value``, ``goal``, ``pass``), ``pass`` (all checks), ``quick``, ``wall_s``.
    """
    from . import airpath_steps as steps
    from . import model_limits as lim
    from .diagnostics import (
        OFFMAP_POINTS,
        RNN_EXCERPTS,
        closed_loop_trace,
        fnn_fuel_sign_agreement_rich,
        fnn_sign_agreement,
        fnn_soot_by_lambda,
        rnn_sign_agreement,
    )

    say = log or (lambda msg: None)
    t_all = time.perf_counter()
    fnn, rnn = _models(models)
    from ..control.airpath import make_airpath as default_airpath

    make_airpath = airpath_factory if airpath_factory is not None else default_airpath
    out: dict[str, Any] = {"quick": bool(quick)}

    say("airpath set-point steps")
    cases = steps.step_cases(steps.grid_points(quick), directions=(1,) if quick else (1, -1))
    rows = steps.run_steps(cases, make_airpath, 3.0 if quick else 6.0)
    ap = steps.summarize(rows)
    out["airpath"] = ap
    out["settle_ratio_pim_median"] = ap["settle_ratio_pim_median"]

    say("FNN vs EM-1 on the off-map actuator grid")
    grid = fnn_sign_agreement(fnn, points=OFFMAP_POINTS[1:4:2] if quick else OFFMAP_POINTS, details=True)
    grid_full = dict(grid)
    grid.pop("grid")
    out["fnn_grid"] = grid
    out["fnn_sign_agreement"] = grid["fraction"]

    say("baseline closed loop: FNN vs EM-1 per lambda_O band and the soot response to fuel")
    t0, dur = QUICK_TRACE_S if quick else (None, None)
    trace = closed_loop_trace(cycle, airpath=make_airpath(), t_start=t0, duration=dur, progress=progress)
    bands = fnn_soot_by_lambda(fnn, trace["signals"], min_samples=20)
    fuel = fnn_fuel_sign_agreement_rich(fnn, trace["x"], trace["signals"])
    out["fnn_closed_loop"] = {"soot_by_lambda": bands, "fuel_sign_rich": fuel, "trace": trace["config"]}
    out["fnn_soot_ratio_by_lambda"] = bands["ratio_by_band"]
    out["fnn_fuel_sign_agreement_rich"] = fuel["fraction"]

    say("limits of the FNN goals: the training data's noise floor and the rich band's coverage (regenerated data)")
    floor, rich = _fnn_limits(fnn, models, quick, trace["signals"])
    st_floor = floor["by_kind"].get("steady", {})
    split = lim.sign_agreement_split(grid_full, model_mae={o: st_floor[o]["fnn_mae_vs_truth"] for o in st_floor})
    out["fnn_sign_informative"] = split
    out["fnn_sign_agreement_informative"] = split["informative"]["fraction"]
    out["fnn_limits"] = {"noise_floor": floor, "rich_band": rich}
    out["fnn_noise_floor_mae"] = {f"{o}_{k}": v[o]["noise_floor_mae"] for k, v in floor["by_kind"].items() for o in v}
    out["fnn_mae_vs_truth"] = {f"{o}_{k}": v[o]["fnn_mae_vs_truth"] for k, v in floor["by_kind"].items() for o in v}
    cl = rich.get("closed_loop", {})
    out["fnn_rich_band_coverage"] = {
        "lambda_max": rich["lambda_max"], "training_rows": rich["training"]["rows"],
        "training_share": rich["training"]["share"],
        "steady_points_dropped": rich.get("steady_set", {}).get("dropped_by_merge_rule"),
        "closed_loop_samples": cl.get("rich_samples"), "closed_loop_share": cl.get("share"),
        "nn_distance_rich": cl.get("nn_distance_median", {}).get("rich"),
        "nn_distance_lean": cl.get("nn_distance_median", {}).get("lean")}

    say("RNN sign test (levers held, plant + airpath against the free-running RNN)")
    # the RNN as the EMPC predicts with it: behind the airpath lags of EMPCConfig (or fed the set-points)
    from ..control.empc import EMPCConfig

    lags = EMPCConfig().airpath_lag_s
    rs = rnn_sign_agreement(rnn, fnn, make_airpath, excerpts=RNN_EXCERPTS[:1] if quick else RNN_EXCERPTS,
                            rnn_inputs="setpoints" if lags is None else "lagged", lags_s=lags or (0.0, 0.0),
                            progress=progress)
    out["rnn"] = rs
    out["rnn_sign_agreement"] = rs["fraction"]
    tr_floor = floor["by_kind"].get("transient", {})
    if tr_floor:                                 # the transient noise floor is the resolution of the plant's change
        metrics = (getattr(rnn, "info", None) or {}).get("metrics", {})
        ri = lim.rnn_sign_informative(rs, {o: tr_floor[o]["noise_floor_mae"] for o in tr_floor},
                                      model_error={o: metrics[f"rnn_vs_fnn_{o}"] for o in tr_floor
                                                   if f"rnn_vs_fnn_{o}" in metrics})
        out["rnn_sign_informative"] = ri
        out["rnn_sign_agreement_informative"] = ri["pairs_informative"]["fraction"]
        out["rnn_sign_agreement_informative_odd"] = ri["informative_odd"]["fraction"]

    g = ap["goals"]
    checks = [
        _check("airpath p_im settling / open loop, median", ap["settle_ratio_pim_median"], "<= 0.5",
               g["settle_ratio_pim_median"]["met"]),
        _check("airpath p_im settling / open loop, worst", ap["settle_ratio_pim_max"], "<= 1.0",
               g["settle_ratio_pim_max"]["met"]),
        _check("airpath chi_egr settling, worst [s]", ap["settle_chi_s_max"], "<= 0.5", g["settle_chi_s_max"]["met"]),
        _check("airpath overshoot, worst [% of step]", ap["overshoot_pct_max"], "<= 10", g["overshoot_pct_max"]["met"]),
        _check("airpath steady error p_im, worst [kPa]", ap["steady_error_pim_kpa_max"], "<= 0.5",
               g["steady_error_pim_kpa_max"]["met"]),
        _check("airpath steady error chi_egr, worst", ap["steady_error_chi_max"], "<= 0.002",
               g["steady_error_chi_max"]["met"]),
        _check("FNN/EM-1 sign agreement, off-map actuator grid", grid["fraction"], ">= 0.90", grid["pass"],
               f"{grid.get('nonconverged', 0)} steady states did not converge"),
        _check("FNN/EM-1 mean soot per lambda_O band, worst abs(ratio - 1)", bands["worst_ratio_error"], "<= 0.15",
               bands["pass"], ", ".join(f"{k}: {v:.2f}" for k, v in bands["ratio_by_band"].items()
                                         if isinstance(v, float) and math.isfinite(v))),
        _check("FNN/EM-1 sign of the soot response to fuel, lambda_O < 1.5", fuel["fraction"], ">= 0.90",
               fuel["pass"], f"{fuel['rich_samples']} rich samples"),
        _check("RNN/plant sign agreement, levers held", rs["fraction"], ">= 0.90", rs["pass"],
               f"{rs['n_pairs']} lever/excerpt pairs"),
    ]
    out["checks"] = checks
    out["pass"] = all(c["pass"] for c in checks)
    out["wall_s"] = time.perf_counter() - t_all
    return out


def format_diagnosis(result: dict[str, Any]) -> str:
    """Return the checks of :func:`diagnose` as a Markdown table with a closing pass/fail line."""
    lines = ["| check | value | goal | pass |", "|---|---|---|---|"]
    for c in result["checks"]:
        v = c["value"]
        vs = f"{v:.3g}" if isinstance(v, float) and math.isfinite(v) else str(v)
        lines.append(f"| {c['check']} | {vs} | {c['goal']} | {'yes' if c['pass'] else 'NO'} |"
                     + (f"\n|   ({c['detail']}) | | | |" if c["detail"] else ""))
    n_ok = sum(c["pass"] for c in result["checks"])
    lines.append("")
    lines.append(f"{n_ok} of {len(result['checks'])} checks pass" + (" (quick run: reduced checks, not the goals' "
                                                                     "figures)" if result.get("quick") else ""))
    lines.extend(_limit_lines(result))
    return "\n".join(lines)


def _limit_lines(res: dict[str, Any]) -> list[str]:
    """Return the lines of the measured limits of the goals (:mod:`lmpc.studies.model_limits`), where the result has them."""
    def f(v, fmt=".3g"):
        return format(v, fmt) if isinstance(v, (int, float)) and math.isfinite(v) else str(v)

    out = []
    nf, mt = res.get("fnn_noise_floor_mae"), res.get("fnn_mae_vs_truth")
    if nf and mt:
        out.append("- FNN test rows, MAE of the recorded targets against the noise-free truth (the noise floor) / of "
                   "the FNN against the truth: " + ", ".join(f"{k} {f(nf[k])} / {f(mt.get(k))}" for k in nf))
    si = res.get("fnn_sign_informative")
    if si:
        out.append(f"- FNN/EM-1 sign agreement on the moves the steady data resolve: {f(si['informative']['fraction'])} "
                   f"({si['informative']['n']} moves); below the resolution: {f(si['below_resolution']['fraction'])} "
                   f"({si['below_resolution']['n']} moves)")
    rc = res.get("fnn_rich_band_coverage")
    if rc:
        out.append(f"- lambda_O < {f(rc['lambda_max'])}: {rc['training_rows']} training rows ({f(rc['training_share'])}), "
                   f"{rc['steady_points_dropped']} steady points dropped by the merge rule; closed loop "
                   f"{rc['closed_loop_samples']} samples, nearest training row at {f(rc['nn_distance_rich'])} "
                   f"(lean samples {f(rc['nn_distance_lean'])}, standardised inputs)")
    ri = res.get("rnn_sign_informative")
    if ri:
        pi = ri["pairs_informative"]
        io = ri.get("informative_odd", {})
        out.append(f"- RNN sign test on the pairs whose plant changes exceed the noise floor: {pi['agree']} of {pi['n']}"
                   + (f"; on the informative outputs whose plant change is not even in the lever (+/- alike): "
                      f"{io['agree']} of {io['n']}" if io else "")
                   + "; failing entries: " + "; ".join(f"{e['lever']} @ {f(e['excerpt'][0], 'g')} s {e['output']} "
                                                      f"(plant {f(e['plant_change'])}, {f(e['above_floor'], '.2g')} x floor)"
                                                      for e in ri["failing"]))
    return (["", "Limits measured (not goals):", *out]) if out else []
