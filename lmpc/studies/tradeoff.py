r"""Accuracy-speed trade-off of the EMPC (``lmpc study tradeoff``): a resumable sweep, its table and Pareto front.

Each cell of the sweep (:mod:`lmpc.studies.sweep`) runs the EMPC of scenario B in closed loop
(:func:`lmpc.studies.solvers.run_empc`) with one configuration

``variant`` (``lti``, ``rti``, ``sqp`` with ``sqp_iter`` = k QPs at most, ``ipopt``) x ``horizon`` (5, 10, 20,
40) x ``tol`` (tolerance preset) x ``warm_start`` x ``form`` (``sparse``; ``condensed``: the states eliminated,
:class:`~lmpc.qp.wrappers.CondensingSolver`) x ``backend``

and records the compute per EMPC step (``step_ms_p50/p99``, ``solve_ms_p50``; the first step, which sets the
solver up, left out), the **closed-loop cost** (the EMPC's paper cost evaluated on the realised closed-loop
trajectory, :func:`lmpc.studies.solvers.closed_loop_cost`) and the emission metrics (cumulative NOx, average and
peak soot, fuel), statuses and failures in series.  :func:`pareto_front` finds the configurations that no other
beats on both compute (p50 per step) and closed-loop cost; :func:`plot_pareto` draws them.

Grids (:func:`tradeoff_cells`)
------------------------------
*default* (a few minutes on two cores): (1) variant x horizon at ``tol=mid``, warm, sparse, OSQP (IPOPT for
``ipopt``), sqp with k in {2, 5}; (2) at ``rti``, N = 10: tolerance {low, mid, high} x warm {on, off} x
{sparse, condensed} x backend {osqp, clarabel, qpsolvers:daqp, qpsolvers:piqp}.  *full*: the whole product
(every installed backend, sqp k in {1, 2, 5, 10}).  Excluded everywhere: cold runs of backends that cannot
warm-start (identical to their warm runs), IPOPT with another form than ``sparse`` or another backend than
``ipopt``.

Every cell carries the whole configuration (scenario, cycle, window, plant), so a cell's id -- and hence resume
-- depends on what it computes only.  The sweep runs on any executor (process pool by default, Dask with
``--scheduler``); the closed-loop results do not depend on it, the timings do (parallel cells share the cores:
use ``--executor process:1`` or ``serial`` for clean timings).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["tradeoff_cell", "tradeoff_cells", "pareto_front", "run_tradeoff", "tradeoff_table", "plot_pareto",
           "TradeoffResult", "DEFAULT_HORIZONS", "VARIANTS", "cell_label", "RESULT_COLUMNS"]

VARIANTS = ("lti", "rti", "sqp", "ipopt")
DEFAULT_HORIZONS = (5, 10, 20, 40)
SWEEP_NAME = "tradeoff"
#: Deterministic result columns (equal whatever the executor); timings come on top.
RESULT_COLUMNS = ("closed_loop_cost", "cum_nox_g", "avg_soot_pct", "peak_soot_pct", "fuel_g", "failures",
                  "non_optimal", "iterations_mean", "steps")
_TIMING_COLUMNS = ("step_ms_p50", "step_ms_p99", "step_ms_sgm", "solve_ms_p50", "solve_ms_p99", "first_step_ms",
                   "update_ms_p50", "linearize_ms_p50", "wall_s")


@functools.lru_cache(maxsize=4)
def _model(path: str | None):
    from .reproduce import default_rnn

    if path is None:
        return default_rnn()
    from ..nn.artifact import load_rnn

    return load_rnn(path).with_inputs(["p_im_kpa", "chi_egr", "w_inj_mg"], ["speed_rpm"])


@functools.lru_cache(maxsize=8)
def _cycle(name: str, window: tuple[float, float] | None):
    from ..cycles import load_cycle

    c = load_cycle(name)
    return c.excerpt(*window) if window is not None else c


def cell_label(cfg: Mapping[str, Any]) -> str:
    """Return a short label of a configuration, e.g. ``rti N10 osqp mid warm`` or ``sqp(k=5) N20 osqp cond``."""
    v = cfg["variant"]
    if v == "sqp":
        v = f"sqp(k={cfg.get('sqp_iter')})"
    parts = [v, f"N{cfg['horizon']}"]
    if cfg["variant"] != "ipopt":
        parts.append(str(cfg["backend"]).replace("qpsolvers:", ""))
    parts.append(str(cfg["tol"]))
    if not cfg.get("warm_start", True):
        parts.append("cold")
    if cfg.get("form") == "condensed":
        parts.append("cond")
    return " ".join(parts)


def tradeoff_cell(config: dict) -> tuple[dict, Any]:
    """Run one cell of the sweep (one closed-loop run); return ``(results, per-step table)`` (module docstring).

    Configuration keys: ``variant``, ``horizon``, ``sqp_iter`` (sqp only, else ``None``), ``tol``,
    ``warm_start``, ``form``, ``backend``, ``scenario``, ``cycle``, ``window`` (``[t0, t1]`` or ``None``),
    ``plant``, optionally ``model`` (an RNN artifact folder; default the shipped RNN).
    """
    from .solvers import run_empc

    window = config.get("window")
    cyc = _cycle(config["cycle"], None if window is None else (float(window[0]), float(window[1])))
    model = _model(config.get("model"))
    variant = config["variant"]
    backend = "ipopt" if variant == "ipopt" else config["backend"]
    r = run_empc(cyc, scenario=config.get("scenario", "B"), backend=backend,
                 variant="rti" if variant == "ipopt" else variant, tol=config["tol"],
                 warm_start=bool(config["warm_start"]), form=config.get("form", "sparse"),
                 horizon=int(config["horizon"]), sqp_iter=config.get("sqp_iter"), plant=config.get("plant", "surrogate"),
                 model=model)
    s = r.summary
    m = s["metrics"]
    res = {k: s[k] for k in ("step_ms_p50", "step_ms_p99", "step_ms_sgm", "solve_ms_p50", "solve_ms_p99",
                             "first_step_ms", "update_ms_p50", "linearize_ms_p50", "iterations_mean", "failures",
                             "non_optimal", "steps", "closed_loop_cost")}
    res.update({k: m[k] for k in ("cum_nox_g", "peak_nox_ppm", "avg_soot_pct", "peak_soot_pct", "fuel_g")})
    res["statuses"] = s["statuses"]
    res["wall_s"] = r.wall_s
    from ..sim.scenarios import load_scenario

    res["scenario_weights"] = dict(load_scenario(config.get("scenario", "B")).empc)
    res["label"] = cell_label(config)
    return res, r.steps


def _installed(names: Sequence[str]) -> list[str]:
    from ..qp.backends import available_solvers

    inst = set(available_solvers())
    return [b for b in names if b in inst]


def tradeoff_cells(*, full: bool = False, variants: Sequence[str] | None = None,
                   horizons: Sequence[int] | None = None, tols: Sequence[str] | None = None,
                   warm: Sequence[bool] | None = None, forms: Sequence[str] | None = None,
                   backends: Sequence[str] | None = None, sqp_iters: Sequence[int] | None = None,
                   scenario: str = "B", cycle: str = "case-study", window: Sequence[float] | None = None,
                   plant: str = "surrogate", model: str | None = None):
    """Return the cells of the trade-off sweep (module docstring).

    With no axis given, the default two-slice grid (or the full product with ``full=True``); any axis given
    turns it into one product grid over the given axes (the others at their default slice values:
    variant ``rti``, horizon 10, tol ``mid``, warm, ``sparse``, ``osqp``, k = 5).

    Returns
    -------
    lmpc.studies.sweep.Grid
    """
    from ..qp.backends import available_solvers
    from ..qp.problem import TOLERANCE_PRESETS
    from .solvers import supports_warm_start
    from .sweep import Grid, canonical_json, grid

    for v in variants or ():
        if v not in VARIANTS:
            raise ConfigurationError(f"variant must be one of {VARIANTS}, got {v!r}")
    for f in forms or ():
        if f not in ("sparse", "condensed"):
            raise ConfigurationError(f"form must be 'sparse' or 'condensed', got {f!r}")
    for t in tols or ():
        if t not in TOLERANCE_PRESETS:
            raise ConfigurationError(f"tol must be one of {sorted(TOLERANCE_PRESETS)}, got {t!r}")
    fixed: dict[str, Any] = {"scenario": [scenario], "cycle": [cycle], "window": [None if window is None else list(map(float, window))],
             "plant": [plant]}
    if model is not None:
        fixed["model"] = [str(model)]
    def exclude(c: dict) -> bool:
        if c["variant"] == "ipopt":
            return c["form"] != "sparse" or c["backend"] != "ipopt" or c["sqp_iter"] is not None
        if c["backend"] == "ipopt":
            return True
        if (c["variant"] == "sqp") != (c["sqp_iter"] is not None):
            return True
        return not c["warm_start"] and not supports_warm_start(c["backend"])

    def product(vs, hs, ts, ws, fs, bs, ks) -> Grid:
        return grid({"variant": list(vs), "horizon": [int(h) for h in hs], "sqp_iter": [None, *map(int, ks)],
                     "tol": list(ts), "warm_start": [bool(w) for w in ws], "form": list(fs),
                     "backend": [*bs, "ipopt"] if "ipopt" in vs else list(bs), **fixed}, exclude=exclude)

    custom = any(a is not None for a in (variants, horizons, tols, warm, forms, backends, sqp_iters))
    if custom:
        return product(variants or ["rti"], horizons or [10], tols or ["mid"],
                       warm if warm is not None else [True], forms or ["sparse"],
                       _installed(backends) if backends else ["osqp"], sqp_iters or [5])
    if full:
        return product(VARIANTS, DEFAULT_HORIZONS, list(TOLERANCE_PRESETS), [True, False], ["sparse", "condensed"],
                       [b for b in available_solvers() if b != "qpsolvers:quadprog"], [1, 2, 5, 10])
    a = product(VARIANTS, DEFAULT_HORIZONS, ["mid"], [True], ["sparse"], ["osqp"], [2, 5])
    b = product(["rti"], [10], ["low", "mid", "high"], [True, False], ["sparse", "condensed"],
                _installed(["osqp", "clarabel", "qpsolvers:daqp", "qpsolvers:piqp"]), [])
    seen, cells = set(), []
    for c in [*a, *b]:
        k = canonical_json(c)
        if k not in seen:
            seen.add(k)
            cells.append(c)
    axes = {k: sorted({canonical_json(c[k]) for c in cells}) for k in cells[0]} if cells else {}
    return Grid(cells, axes, a.n_excluded + b.n_excluded)


def pareto_front(x: Sequence[float], y: Sequence[float]) -> np.ndarray:
    """Boolean mask of the points not dominated when minimising both ``x`` and ``y``.

    A point is dominated when another point is at least as good in both coordinates and strictly better in one.
    Points with a non-finite coordinate are never on the front; identical points are all on it.
    """
    xa = np.asarray(x, dtype=float).reshape(-1)
    ya = np.asarray(y, dtype=float).reshape(-1)
    if xa.shape != ya.shape:
        raise ConfigurationError(f"pareto_front: x and y must have the same length, got {xa.size} and {ya.size}")
    ok = np.isfinite(xa) & np.isfinite(ya)
    mask = np.zeros(xa.size, dtype=np.bool_)
    for i in np.flatnonzero(ok):
        le = ok & (xa <= xa[i]) & (ya <= ya[i])
        lt = (xa < xa[i]) | (ya < ya[i])
        mask[i] = not np.any(le & lt)
    return mask


def tradeoff_table(sweep: Any, timings: bool = True):
    """Return the sweep as a table, one row per finished cell.

    Columns: the configuration, ``label``, the results and ``pareto`` (on the front of ``step_ms_p50``
    against ``closed_loop_cost``).  With ``timings=False`` the timing columns are left out
    (what remains does not depend on the executor).
    """
    df = sweep.to_pandas()
    if "status" in df:
        df = df[df["status"] == "ok"].copy()
    keep = [c for c in df.columns if c not in ("seed", "error")]
    df = df[keep]
    if len(df) and "step_ms_p50" in df:
        df["pareto"] = pareto_front(df["step_ms_p50"], df["closed_loop_cost"])
        ref = df[(df["variant"] == "ipopt") & (df["horizon"] == 10) & (df["tol"] == "mid")]
        if len(ref):
            c0 = float(ref["closed_loop_cost"].iloc[0])
            df["cost_delta_vs_ipopt_pct"] = 100.0 * (df["closed_loop_cost"] - c0) / abs(c0)
    if not timings:
        df = df.drop(columns=[c for c in (*_TIMING_COLUMNS, "pareto") if c in df.columns])
    return df.reset_index(drop=True)


def plot_pareto(df: Any, path: str | Path, *, title: str | None = None, label_all: bool | None = None) -> Path:
    """Plot the trade-off figure: compute per step against closed-loop cost, and cumulative NOx against compute.

    Left: compute p50 per step (log x) against the closed-loop cost, given as the excess over the best cell
    in % (symlog y, so that differences of 1e-4 % and of 1 % are both visible), the Pareto front highlighted
    and labelled.  Right: cumulative NOx against compute (the emission side of the trade-off).
    """
    from .plots import pyplot, save_figure

    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [3, 2]})
    markers = {"lti": "s", "rti": "o", "sqp": "^", "ipopt": "D"}
    best = float(np.nanmin(df["closed_loop_cost"]))
    excess = 100.0 * (df["closed_loop_cost"] - best) / abs(best)
    for v, sub in df.groupby("variant"):
        e = excess[sub.index]
        ax.scatter(sub["step_ms_p50"], e, marker=markers.get(v, "o"), s=30, alpha=0.5, label=v)
        bx.scatter(sub["step_ms_p50"], sub["cum_nox_g"], marker=markers.get(v, "o"), s=30, alpha=0.5, label=v)
    front = df[df["pareto"]].sort_values("step_ms_p50")
    fe = excess[front.index]
    ax.step(front["step_ms_p50"], fe, where="post", color="crimson", lw=1.5, label="Pareto front")
    ax.scatter(front["step_ms_p50"], fe, s=80, facecolors="none", edgecolors="crimson", lw=1.5)
    bx.scatter(front["step_ms_p50"], front["cum_nox_g"], s=80, facecolors="none", edgecolors="crimson", lw=1.5,
               label="Pareto front (cost)")
    label_all = len(df) <= 20 if label_all is None else label_all
    lab = df if label_all else front
    for i, (idx, r) in enumerate(lab.sort_values("step_ms_p50").iterrows()):
        ax.annotate(r["label"], (r["step_ms_p50"], excess[idx]), fontsize=7, xytext=(6, 8 + 11 * (i % 4)),
                    textcoords="offset points", color="crimson" if r["pareto"] else "0.3",
                    arrowprops={"arrowstyle": "-", "color": "0.6", "lw": 0.5})
    pos = excess[excess > 0]
    lin = float(pos.min()) if len(pos) else 1e-6
    ax.set_yscale("symlog", linthresh=max(lin, 1e-9))
    for a in (ax, bx):
        a.set_xscale("log")
        a.set_xlabel("EMPC compute per step, p50 [ms] (log)")
        a.grid(True, which="both", alpha=0.3)
    ax.set_ylabel(f"closed-loop cost above the best cell [%] (best = {best:.4f}; symlog)")
    bx.set_ylabel("cumulative NOx [g]")
    ax.set_title(title or "Accuracy-speed trade-off: closed-loop cost against compute")
    bx.set_title("Emissions against compute")
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return save_figure(fig, path)


@dataclass
class TradeoffResult:
    """The sweep's result, its table and the written files."""

    sweep: Any
    table: Any
    files: dict[str, Path]

    def to_json(self) -> dict[str, Any]:
        """Return the study as JSON-ready data (the table, non-finite values as ``None``, sweep counts, machine)."""
        from ..io import machine_info
        from .solvers import solver_versions

        rows = []
        for r in self.table.to_dict(orient="records"):
            rows.append({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in r.items()})
        return {"benchmark": "tradeoff", "sweep": str(self.sweep.out_dir), "n_cells": len(self.sweep.cell_ids),
                "computed": len(self.sweep.computed), "skipped": len(self.sweep.skipped),
                "failed": [{"config": f.get("config"), "error": f.get("error", {}).get("message")}
                           for f in self.sweep.failed],
                "results": rows, "pareto": [r["label"] for r in rows if r.get("pareto")],
                "machine": machine_info(), "versions": solver_versions()}


def _markdown(df: Any, fig: Path | None, out: Path, cells_info: str) -> str:
    from .solvers import md_table

    cols = ["label", "variant", "horizon", "sqp_iter", "tol", "warm_start", "form", "backend", "step_ms_p50",
            "step_ms_p99", "closed_loop_cost", "cost_delta_vs_ipopt_pct", "cum_nox_g", "avg_soot_pct",
            "peak_soot_pct", "fuel_g", "failures"]
    cols = [c for c in cols if c in df.columns]
    lines = ["# Accuracy-speed trade-off of the EMPC", "", cells_info, "",
             "Compute = EMPC step time per 0.1 s sample (p50/p99, first step left out); closed-loop cost = the "
             "EMPC's paper cost on the realised closed-loop trajectory (lower is better).", "",
             "## Pareto front (p50 compute against closed-loop cost)", ""]
    front = df[df["pareto"]].sort_values("step_ms_p50") if "pareto" in df else df.iloc[:0]
    lines.append(md_table(cols, front[cols].values.tolist()))
    lines += ["", "## All cells", "", md_table(cols + ["pareto"], df.sort_values(["variant", "horizon"])
                                                [cols + ["pareto"]].values.tolist())]
    if fig is not None:
        lines += ["", "## Figure", "", f"![pareto]({fig.relative_to(out)})"]
    return "\n".join(lines) + "\n"


def run_tradeoff(out_dir: str | Path = "out/tradeoff", cells: Sequence[Mapping[str, Any]] | None = None, *,
                 executor: Any = None, progress: bool = True, figures: bool = True, retry_errors: bool = True,
                 **cell_options: Any) -> TradeoffResult:
    """Run (or resume) the sweep in ``out_dir/sweep`` and write ``tradeoff.md``, ``tradeoff.json``, ``pareto.png``.

    ``cells`` default :func:`tradeoff_cells` ``(**cell_options)``.
    """
    from ..io import write_json_atomic, write_text_atomic
    from .sweep import run_sweep

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cells is None:
        cells = tradeoff_cells(**cell_options)
    elif cell_options:
        raise ConfigurationError("give either cells or grid options, not both")
    res = run_sweep(SWEEP_NAME, "lmpc.studies.tradeoff:tradeoff_cell", cells, out / "sweep", executor=executor,
                    progress=progress, retry_errors=retry_errors)
    df = tradeoff_table(res)
    files: dict[str, Path] = {}
    fig = None
    if figures and len(df):
        fig = plot_pareto(df, out / "pareto.png")
        files["figure"] = fig
    c0 = cells[0] if len(cells) else {}
    info = (f"{len(res.cell_ids)} cells ({len(res.computed)} computed now, {len(res.skipped)} found done, "
            f"{len(res.failed)} failed); scenario {c0.get('scenario')}, cycle {c0.get('cycle')}"
            + (f" {c0.get('window')} s" if c0.get("window") else "") + f", plant `{c0.get('plant')}`.")
    files["markdown"] = write_text_atomic(out / "tradeoff.md", _markdown(df, fig, out, info))
    result = TradeoffResult(sweep=res, table=df, files=files)
    files["json"] = write_json_atomic(out / "tradeoff.json", result.to_json())
    return result
