r"""Solver-backend comparison in closed loop (``lmpc bench solvers`` / ``lmpc study solvers``).

For every QP backend (OSQP, Clarabel, every installed ``qpsolvers:<name>``, cvxpy) and the IPOPT reference,
the EMPC of scenario B (variant ``rti`` by default) runs in closed loop over the case study and the WHTC (an
excerpt by default, the whole cycle with ``full=True``).  Per run the EMPC's own per-step records are kept
(through :class:`StepRecorder`, a transparent wrapper of the supervisor), so the study does not depend on
what the plant loop logs.

Per (backend, warm/cold, cycle):

* ``solve_ms_*`` (the backend's solve call) and ``step_ms_*`` (the whole EMPC step: targets, linearization,
  QP update, solve, read-back) -- p50, p95, p99, max and the **shifted geometric mean**
  :math:`\mathrm{sgm}_s(t) = \exp\big(\tfrac1n\sum_i \ln(t_i + s)\big) - s` with the shift
  :math:`s = 10\ \mu s` (:data:`SGM_SHIFT_S`; the shift keeps the mean from being dominated by the very short
  steps, as in Mittelmann's and qpbenchmark's tables).  The first step (which sets the solver up) is left out
  of these statistics and reported as ``first_step_ms``.
* iterations (mean, p50, max), status counts, non-optimal steps, fallbacks and ``failures``: the **longest run
  of consecutive non-optimal steps** (:func:`longest_failure_run`; ``inaccurate`` counts as non-optimal).
* closed-loop metrics (:mod:`lmpc.sim.metrics`) and ``metric_delta_vs_ipopt_pct``: the % change of cumulative
  NOx, average and peak soot and fuel against the IPOPT run of the same cycle
  (:func:`~lmpc.sim.metrics.relative_change`; IPOPT against itself is 0 by construction).

Fairness rules (:func:`fairness_notes`)
---------------------------------------
Same tolerance preset for every solver (``mid`` = 1e-6 by default, mapped onto each backend's own stopping
criteria: :func:`tolerance_mapping`), same iteration limit (1000 for the QP backends, 200 for IPOPT), the same
problem (the same OCP, the same scaled sparse transcription, the same RNN, the same cycle excerpt, scenario and
initial state; the closed loop is deterministic, no random numbers are drawn), the same CPU pinning for every
run (``cpu``), the versions of every solver package recorded.  Backends that cannot warm-start
(``supports_warm_start`` False: interior-point methods, HiGHS, quadprog) are run once and marked; the others
run warm and cold.

QP test set
-----------
:func:`export_qp_set` replays the EMPC once with a recording wrapper around its QP backend
(:class:`~lmpc.qp.wrappers.QPRecorder`; a separate run, so the timed runs are not disturbed) and writes every
k-th QP in the qpsolvers/qpbenchmark ``.npz`` format (``P, q, G, h, A, b, lb, ub``; :mod:`lmpc.studies.qpset`),
a reference solution per problem (Clarabel, ``high`` tolerance) under ``solutions/`` and a ``manifest.json``.
"""

from __future__ import annotations

import functools
import json
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..qp.wrappers import CondensingSolver, QPRecorder

__all__ = [
    "SGM_SHIFT_S",
    "METRIC_KEYS",
    "PLANTS",
    "StepRecorder",
    "shifted_geomean",
    "longest_failure_run",
    "time_stats",
    "closed_loop_cost",
    "make_runner",
    "default_backends",
    "tolerance_mapping",
    "fairness_notes",
    "run_empc",
    "EMPCRun",
    "SolverComparison",
    "compare_solvers",
    "export_qp_set",
    "solver_versions",
]

#: Shift of the shifted geometric mean [s] (10 µs).
SGM_SHIFT_S = 1e-5
#: Metrics compared against IPOPT (keys of :class:`lmpc.sim.metrics.Metrics`).
METRIC_KEYS = ("cum_nox_g", "avg_soot_pct", "peak_soot_pct", "fuel_g")
PLANTS = ("hierarchical", "surrogate")
#: The iteration limit of every QP backend (the QP core's default, lower than the EMPC's own
#: :data:`lmpc.control.empc.EMPC_MAX_ITER`) and of IPOPT.
QP_MAX_ITER = 1000
IPOPT_MAX_ITER = 200

_NOX = ("nox_ppm", "nox")
_SOOT = ("soot_pct", "soot")
_NE = ("N_e", "n_e", "speed_rpm", "n_e_rpm")
_WTRG = ("w_inj_trg", "w_trg", "w_inj_trg_mg")

_SOLVER_PACKAGES = ("numpy", "scipy", "casadi", "osqp", "clarabel", "qpsolvers", "cvxpy", "daqp", "piqp",
                    "proxsuite", "highspy", "quadprog", "scs", "pandas", "pyarrow")


def solver_versions() -> dict[str, str]:
    """Installed versions of the numerical packages and of every solver compared here."""
    from ..io import package_versions

    return package_versions(_SOLVER_PACKAGES)


# ================================================================================================ statistics
def shifted_geomean(values: Sequence[float] | np.ndarray, shift: float = SGM_SHIFT_S) -> float:
    r"""Shifted geometric mean :math:`\exp(\frac1n\sum_i\ln(v_i + s)) - s` of the finite values (NaN if none).

    Parameters
    ----------
    values : array_like
        Non-negative values (times); non-finite entries are ignored.
    shift : float
        The shift :math:`s > 0`, in the unit of ``values`` (default 10 µs for values in seconds).
    """
    if not shift > 0:
        raise ConfigurationError(f"shift must be > 0, got {shift!r}")
    v = np.asarray(values, dtype=float).reshape(-1)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan")
    if np.any(v < 0):
        raise ConfigurationError("shifted_geomean: values must be >= 0")
    return float(np.exp(np.mean(np.log(v + shift))) - shift)


def longest_failure_run(statuses: Sequence[Any], ok: Sequence[str] = ("optimal",)) -> int:
    """Length of the longest run of consecutive statuses that are not in ``ok`` (0 when all are ok)."""
    okset = {str(s) for s in ok}
    best = cur = 0
    for s in statuses:
        if str(s) in okset:
            cur = 0
        else:
            cur += 1
            best = max(best, cur)
    return best


def time_stats(seconds: Sequence[float] | np.ndarray, prefix: str, shift_s: float = SGM_SHIFT_S) -> dict[str, float]:
    """``{prefix}_ms_p50/p95/p99/max/mean/sgm`` of per-step times given in seconds (reported in ms)."""
    t = np.asarray(seconds, dtype=float).reshape(-1)
    t = t[np.isfinite(t)]
    keys = ("p50", "p95", "p99", "max", "mean", "sgm")
    if t.size == 0:
        return {f"{prefix}_ms_{k}": float("nan") for k in keys}
    p50, p95, p99 = np.percentile(t, [50, 95, 99])
    vals = (p50, p95, p99, t.max(), t.mean(), shifted_geomean(t, shift_s))
    return {f"{prefix}_ms_{k}": float(v) * 1e3 for k, v in zip(keys, vals)}


# ================================================================================================ wrappers
def _get(m: Mapping[str, Any], names: Sequence[str]) -> float:
    for n in names:
        if n in m:
            try:
                return float(m[n])
            except (TypeError, ValueError):
                return float("nan")
    return float("nan")


class StepRecorder:
    """A transparent wrapper of a supervisor that records every :class:`~lmpc.control.base.ControlStep`.

    ``step`` and ``reset`` are forwarded; every other attribute is read from the wrapped supervisor (so runners
    that look at ``supervisor.N``, ``.config`` or ``.maps`` see the EMPC's).  Recording costs a few
    microseconds per step, *outside* the EMPC's own timings.
    """

    def __init__(self, inner: Any) -> None:
        self.__dict__["_inner"] = inner
        self.__dict__["records"] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["_inner"], name)

    def __setattr__(self, name: str, value: Any) -> None:
        setattr(self.__dict__["_inner"], name, value)

    @property
    def inner(self) -> Any:
        """The wrapped controller."""
        return self.__dict__["_inner"]

    def reset(self, *args: Any, **kwargs: Any) -> Any:
        """Reset the wrapped controller (arguments passed on)."""
        return self.inner.reset(*args, **kwargs)

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None):
        """Run the wrapped controller's step and record its status, iterations, timings and the measurement."""
        s = self.inner.step(measurement, references)
        tm = s.timings
        u = np.asarray(s.u, dtype=float)
        self.records.append((
            str(s.status), int(s.iterations), s.fallback or "",
            float(tm.get("total", np.nan)), float(tm.get("solve", np.nan)), float(tm.get("update", np.nan)),
            float(tm.get("linearize", np.nan)),
            _get(measurement, _NOX), _get(measurement, _SOOT), _get(measurement, _NE), _get(measurement, _WTRG),
            float(u[0]), float(u[1]), float(u[2]),
            float(s.info.get("p_im_trg", np.nan)), float(s.info.get("chi_trg", np.nan)),
            float(s.info.get("w_inj_trg", np.nan))))
        return s

    COLUMNS = ("status", "iterations", "fallback", "total_s", "solve_s", "update_s", "linearize_s", "nox_ppm",
               "soot_pct", "n_e", "w_inj_trg", "u_p_im_kpa", "u_chi", "u_w_inj_mg", "p_im_trg_kpa", "chi_trg",
               "w_trg_mg")

    def to_frame(self, dt: float | None = None):
        """Return the records as a DataFrame (one row per EMPC step; ``time_s`` = step x ``dt``)."""
        import pandas as pd

        df = pd.DataFrame(self.records, columns=list(self.COLUMNS))
        if dt is None:
            dt = float(getattr(getattr(self.inner, "config", None), "dt", 0.1))
        df.insert(0, "time_s", np.arange(len(df)) * dt)
        df.insert(0, "step", np.arange(len(df)))
        return df


# ================================================================================================ closed loop
def closed_loop_cost(frame: Any, config: Any) -> float:
    r"""Return the EMPC's paper cost (:func:`lmpc.control.empc.paper_cost`) on the realised closed-loop trajectory.

    With the recorded EMPC steps :math:`k = 0..T-1` (measured :math:`x_k`, applied :math:`u_k`, map targets),
    the input terms run over the moves :math:`u_0..u_{T-2}` and the state terms over the measured states
    :math:`x_1..x_{T-1}` (the result of those moves), :math:`u_{-1}` = the map targets at :math:`k = 0` (the
    EMPC's own reset):

    .. math::

        J_{cl} = \sum_{k=0}^{T-2}\big[\alpha(p^{trg}_k - p_k)^2 + \beta(\chi^{trg}_k - \chi_k)^2
            + \gamma|w^{trg}_k - w_k| + \Delta u_k^\top R\,\Delta u_k\big]
            + \sum_{k=1}^{T-1}\big[\eta|\mathrm{NOx}_k| + \zeta\max(0, \mathrm{Soot}_k - \mathrm{Soot}^{lim})\big].

    Parameters
    ----------
    frame : DataFrame
        :meth:`StepRecorder.to_frame` of a run.
    config : EMPCConfig
        The weights (and the soot limit) of the scenario.
    """
    from ..control.empc import paper_cost

    T = len(frame)
    if T < 2:
        raise ConfigurationError("closed_loop_cost needs at least 2 recorded steps")
    X = np.column_stack([frame["nox_ppm"], frame["soot_pct"]]).astype(float)
    U = np.column_stack([frame["u_p_im_kpa"], frame["u_chi"], frame["u_w_inj_mg"]]).astype(float)[:-1]
    pt = np.asarray(frame["p_im_trg_kpa"], float)
    ct = np.asarray(frame["chi_trg"], float)
    wt = np.asarray(frame["w_trg_mg"], float)
    u_prev = np.array([pt[0], ct[0], wt[0]])
    return paper_cost(X, U, u_prev, pt[:-1], ct[:-1], wt[:-1], config)


def make_runner(plant: str, model: Any):
    """Return the closed-loop runner of ``plant``.

    ``hierarchical``: :func:`lmpc.studies.reproduce.hierarchical_runner`, ``surrogate``:
    :func:`~lmpc.studies.reproduce.rnn_surrogate_runner` around ``model``.
    """
    from .reproduce import hierarchical_runner, rnn_surrogate_runner

    if plant == "surrogate":
        return rnn_surrogate_runner(model)
    if plant == "hierarchical":
        return hierarchical_runner()
    raise ConfigurationError(f"plant must be one of {list(PLANTS)}, got {plant!r}")


@dataclass
class EMPCRun:
    """One closed-loop EMPC run: the per-step records, metrics, statistics and closed-loop cost."""

    backend: str
    warm_start: bool
    cycle: str
    steps: Any                                  # DataFrame of StepRecorder.to_frame()
    metrics: Any                                # lmpc.sim.metrics.Metrics
    summary: dict[str, Any] = field(default_factory=dict)
    wall_s: float = 0.0
    qp_records: list[dict[str, Any]] = field(default_factory=list)


def _summary(df: Any, cfg: Any) -> dict[str, Any]:
    from collections import Counter

    timed = df.iloc[1:] if len(df) > 1 else df
    out: dict[str, Any] = {"steps": int(len(df)), "first_step_ms": float(df["total_s"].iloc[0]) * 1e3}
    out.update(time_stats(timed["solve_s"], "solve"))
    out.update(time_stats(timed["total_s"], "step"))
    out.update(time_stats(timed["update_s"], "update"))
    out.update(time_stats(timed["linearize_s"], "linearize"))
    it = np.asarray(df["iterations"], dtype=float)
    out["iterations_mean"] = float(it.mean())
    out["iterations_p50"] = float(np.percentile(it, 50))
    out["iterations_max"] = int(it.max())
    st = list(df["status"])
    out["statuses"] = dict(Counter(st))
    out["non_optimal"] = int(sum(1 for s in st if s != "optimal"))
    out["failures"] = longest_failure_run(st)
    out["fallbacks"] = {k: v for k, v in Counter(df["fallback"]).items() if k}
    out["closed_loop_cost"] = closed_loop_cost(df, cfg)
    return out


def run_empc(cycle: Any, *, scenario: str | Any = "B", backend: str = "osqp", variant: str = "rti",
             tol: str | float = "mid", warm_start: bool = True, form: str = "sparse", horizon: int | None = None,
             sqp_iter: int | None = None, plant: str = "surrogate", model: Any = None, maps: Any = None,
             record_qps_every: int | None = None, max_iter: int | None = None, progress: bool = False) -> EMPCRun:
    """One closed-loop EMPC run with its per-step records (the building block of both studies).

    Parameters
    ----------
    cycle : DriveCycle
    scenario : str or Scenario
        Default ``B`` (high NOx weight, no soot limit).
    backend : str
        A QP backend name (``make_solver``) or ``"ipopt"`` (the ``ipopt`` variant, whatever ``variant`` says).
    variant : {"lti", "rti", "sqp"}
        Ignored for ``backend="ipopt"``.
    tol : preset or float
        Tolerance preset for the QP backend (``tol=``) or IPOPT (``tol`` = the preset's value).
    warm_start : bool
        The backend's (or IPOPT's) warm start.
    form : {"sparse", "condensed"}
        ``condensed`` wraps the backend in :class:`~lmpc.qp.wrappers.CondensingSolver`.
    horizon, sqp_iter : int, optional
        ``N`` and ``sqp_max_iter`` (default: the scenario's).
    plant : {"hierarchical", "surrogate"}
    record_qps_every : int, optional
        Record every k-th QP (:class:`~lmpc.qp.wrappers.QPRecorder`) in :attr:`EMPCRun.qp_records` (for the QP test set).
    max_iter : int, optional
        Iteration limit (default 1000 for QP backends, 200 for IPOPT).
    """
    from ..qp.problem import tolerance
    from ..sim.scenarios import Scenario, load_scenario
    from .reproduce import default_rnn, run_case

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if model is None:
        model = default_rnn()
    if form not in ("sparse", "condensed"):
        raise ConfigurationError(f"form must be 'sparse' or 'condensed', got {form!r}")
    overrides: dict[str, Any] = {}
    if horizon is not None:
        overrides["N"] = int(horizon)
    if backend == "ipopt":
        overrides["variant"] = "ipopt"
        overrides["ipopt_options"] = {"tol": tolerance(tol), "max_iter": int(max_iter or IPOPT_MAX_ITER),
                                      "warm_start": bool(warm_start)}
        if form != "sparse":
            raise ConfigurationError("the ipopt backend solves the NLP; form must be 'sparse'")
    else:
        if variant not in ("lti", "rti", "sqp"):
            raise ConfigurationError(f"variant must be lti, rti or sqp for a QP backend, got {variant!r}")
        overrides["variant"] = variant
        overrides["solver"] = backend
        overrides["solver_options"] = {"tol": tol, "max_iter": int(max_iter or QP_MAX_ITER),
                                       "warm_start": bool(warm_start)}
        if variant == "sqp" and sqp_iter is not None:
            overrides["sqp_max_iter"] = int(sqp_iter)
    cfg = sc.empc_config(**overrides)
    holder: list[StepRecorder] = []
    qrec: list[QPRecorder] = []
    inner = make_runner(plant, model)

    def runner(cyc: Any, supervisor: Any, **kw: Any):
        if getattr(supervisor, "qp_layout", None) is not None:
            if form == "condensed":
                supervisor.wrap_solver(lambda s: CondensingSolver(s, supervisor.qp_layout))
            if record_qps_every:
                def recorder(s: Any) -> QPRecorder:
                    qrec.append(QPRecorder(s, record_qps_every))
                    return qrec[-1]

                supervisor.wrap_solver(recorder)
        rec = StepRecorder(supervisor)
        holder.append(rec)
        return inner(cyc, rec, **kw)

    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        case = run_case(cycle, sc, model=model, maps=maps, runner=runner, progress=progress, **overrides)
    wall = time.perf_counter() - t0
    df = holder[0].to_frame(cfg.dt)
    summ = _summary(df, cfg)
    summ["metrics"] = case.require_metrics().to_dict()
    return EMPCRun(backend=backend, warm_start=bool(warm_start), cycle=cycle.name, steps=df, metrics=case.metrics,
                   summary=summ, wall_s=wall, qp_records=qrec[0].records if qrec else [])


# ================================================================================================ the comparison
def default_backends() -> list[str]:
    """osqp, clarabel, every installed ``qpsolvers:<name>`` and cvxpy (those installed), in that order."""
    from ..qp.backends import available_solvers

    inst = available_solvers()
    out: list[str] = [b for b in ("osqp", "clarabel") if b in inst]
    out += [b for b in inst if b.startswith("qpsolvers:")]
    out += [b for b in inst if b == "cvxpy"]
    return out


@functools.cache
def supports_warm_start(backend: str) -> bool:
    """Whether the backend uses a warm start (IPOPT: yes, from its previous solution)."""
    if backend == "ipopt":
        return True
    if backend in ("cvxpy", "cvxpy:CLARABEL"):
        return False        # cvxpy forwards warm_start, but its default solver (Clarabel) has no warm start
    from ..qp.backends import make_solver

    try:
        return bool(make_solver(backend).supports_warm_start)
    except Exception:  # noqa: BLE001 - not installed: reported where it is run
        return False


def tolerance_mapping(backend: str, tol: str | float = "mid") -> str:
    """How the tolerance preset ``tol`` reaches the backend's own options (a short text)."""
    from ..qp.problem import tolerance

    v = tolerance(tol)
    if backend == "ipopt":
        return f"tol={v:g}, acceptable_tol={100 * v:g} (NMPC)"
    if backend == "osqp":
        return f"eps_abs=eps_rel={v:g} (polish off)"
    if backend == "clarabel":
        return f"tol_gap_abs=tol_gap_rel=tol_feas={v:g}"
    if backend.startswith("cvxpy"):
        sub = backend.split(":", 1)[1] if ":" in backend else "CLARABEL"
        return f"cvxpy -> {sub}: " + ("tol_gap_abs=tol_gap_rel=tol_feas" if sub == "CLARABEL" else "eps_abs=eps_rel") \
            + f"={v:g}"
    if backend.startswith("qpsolvers:"):
        from ..qp.backends.qpsolvers_backend import SOLVER_OPTION_NAMES

        name = backend.split(":", 1)[1]
        keys = SOLVER_OPTION_NAMES.get(name, {}).get("tol", ())
        if not keys:
            return "no tolerance option (exact active-set method)"
        extra = " (+ duality-gap check at tol)" if name == "proxqp" else ""
        return "=".join(keys) + f"={v:g}" + extra
    return f"tol={v:g}"


def fairness_notes(tol: str | float, cpu: int | None) -> list[str]:
    """Return the fairness rules of the comparison, as Markdown bullets."""
    from ..qp.problem import tolerance

    return [
        f"Same tolerance preset for every solver: `{tol}` = {tolerance(tol):g}, mapped onto each backend's "
        "own stopping criteria (table below); same iteration limit: "
        f"{QP_MAX_ITER} for the QP backends, {IPOPT_MAX_ITER} for IPOPT.",
        "Same problem: one OCP (scenario B), the same scaled sparse transcription for every QP backend (the "
        "conic, qpsolvers and cvxpy backends split the same rows), the same shipped RNN, the same cycles and "
        "excerpt, the same initial state; the closed loop is deterministic (no random numbers are drawn).",
        "Same pinning: " + (f"the whole process on CPU {cpu} for every run." if cpu is not None and cpu >= 0
                            else "no pinning."),
        "Timings are the EMPC's own per-step records (`solve` = the backend's solve call; `step` = the whole "
        "EMPC step); the first step, which sets the solver up, is left out and reported as `first_step_ms`.",
        "Backends without a warm start (interior point: Clarabel, PIQP, cvxpy -> Clarabel; HiGHS; quadprog) run "
        "once; the others warm and cold.",
        "Versions of every solver package are recorded in the JSON (`versions`).",
    ]


@dataclass
class SolverComparison:
    """The result of :func:`compare_solvers`: one row per (backend, warm/cold, cycle), plus the runs."""

    rows: list[dict[str, Any]]
    runs: dict[tuple[str, bool, str], EMPCRun]
    settings: dict[str, Any]
    qp_set: dict[str, Any] | None = None

    def to_pandas(self):
        """Return the rows as a ``pandas.DataFrame`` (the metric deltas against IPOPT flattened to ``delta_*``)."""
        import pandas as pd

        flat = []
        for r in self.rows:
            d = {k: v for k, v in r.items() if not isinstance(v, dict)}
            for k, v in (r.get("metric_delta_vs_ipopt_pct") or {}).items():
                d[f"delta_{k}"] = v
            flat.append(d)
        return pd.DataFrame(flat)

    def to_json(self) -> dict[str, Any]:
        """Return the comparison as JSON-ready data (settings, rows, QP set, machine, versions)."""
        from ..io import machine_info

        return {"benchmark": "solvers", **self.settings, "results": self.rows, "qp_set": self.qp_set,
                "machine": machine_info(), "versions": solver_versions()}

    def markdown(self, figures: Sequence[Path] = (), root: Path | None = None) -> str:
        """Return the comparison as a Markdown report (with ``figures``, relative to ``root``)."""
        return _markdown(self, figures, root)


def compare_solvers(backends: Sequence[str] | None = None, *, cycles: Sequence[str] = ("case-study", "whtc"),
                    whtc_window: tuple[float, float] | None = (0.0, 300.0), scenario: str | Any = "B",
                    variant: str = "rti", tol: str | float = "mid", warm_cold: bool = True,
                    plant: str = "surrogate", export_dir: str | Path | None = None, export_every: int = 10,
                    cpu: int | None = None, model: Any = None, progress: bool = True,
                    save_steps: str | Path | None = None) -> SolverComparison:
    """Run the comparison (module docstring).

    Parameters
    ----------
    backends : list of str, optional
        QP backends (default :func:`default_backends`); IPOPT is always added as the reference.
    cycles : sequence of names of :func:`lmpc.cycles.load_cycle` or of DriveCycle objects
        ``whtc`` (by name) is cut to ``whtc_window`` (seconds; ``None`` = the whole cycle).
    warm_cold : bool
        Also run warm-start-capable backends cold.
    export_dir : path, optional
        Write the QP test set there (:func:`export_qp_set`, every ``export_every``-th QP of each cycle).
    cpu : int, optional
        Recorded as the pinning (the caller pins; :func:`lmpc.bench.solvers.main` does).
    save_steps : path, optional
        Folder for the per-step tables (``<cycle>__<backend>__<warm|cold>.parquet``).
    """
    from tqdm.auto import tqdm

    from ..cycles import load_cycle
    from ..sim.metrics import relative_change
    from ..sim.scenarios import Scenario, load_scenario
    from .reproduce import default_rnn

    if model is None:
        model = default_rnn()
    # one Scenario object for every run: the same weights whatever happens to the TOML file meanwhile
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    qp_backends = list(backends) if backends is not None else default_backends()
    qp_backends = [b for b in qp_backends if b != "ipopt"]
    loaded = {}
    for c in cycles:
        if isinstance(c, str):
            cyc = load_cycle(c)
            if c == "whtc" and whtc_window is not None:
                cyc = cyc.excerpt(*whtc_window)
        else:                                   # a DriveCycle given directly (tests, excerpts)
            cyc, c = c, c.name
        loaded[c] = cyc
    plan: list[tuple[str, bool]] = [("ipopt", True)]
    if warm_cold:
        plan.append(("ipopt", False))
    for b in qp_backends:
        plan.append((b, True))
        if warm_cold and supports_warm_start(b):
            plan.append((b, False))
    runs: dict[tuple[str, bool, str], EMPCRun] = {}
    errors: dict[tuple[str, bool, str], str] = {}
    bar = tqdm(total=len(plan) * len(loaded), disable=not progress, desc="solver runs")
    for cname, cyc in loaded.items():
        for b, warm in plan:
            bar.set_postfix_str(f"{cname}/{b}/{'warm' if warm else 'cold'}")
            try:
                runs[(b, warm, cname)] = run_empc(cyc, scenario=sc, backend=b, variant=variant, tol=tol,
                                                  warm_start=warm, plant=plant, model=model)
            except Exception as exc:  # noqa: BLE001 - a backend that cannot run is a result, not a crash
                errors[(b, warm, cname)] = f"{type(exc).__name__}: {exc}"
            bar.update(1)
    bar.close()
    rows = []
    for cname in loaded:
        ref = runs.get(("ipopt", True, cname))
        for b, warm in plan:
            key = (b, warm, cname)
            row: dict[str, Any] = {"backend": b, "warm_start": warm, "cycle": cname,
                                   "warm_start_supported": supports_warm_start(b),
                                   "tolerance": tolerance_mapping(b, tol)}
            if key in errors:
                row["error"] = errors[key]
                rows.append(row)
                continue
            r = runs[key]
            row.update({k: v for k, v in r.summary.items() if k != "metrics"})
            row["wall_s"] = r.wall_s
            row["metrics"] = r.summary["metrics"]
            if ref is not None:
                ch = relative_change(r.metrics, ref.metrics)
                row["metric_delta_vs_ipopt_pct"] = {k: ch[k] for k in METRIC_KEYS}
            else:
                row["metric_delta_vs_ipopt_pct"] = None
            rows.append(row)
    if save_steps is not None:
        from ..io import atomic_path

        d = Path(save_steps)
        d.mkdir(parents=True, exist_ok=True)
        for (b, warm, cname), r in runs.items():
            p = d / f"{cname}__{b.replace(':', '-')}__{'warm' if warm else 'cold'}.parquet"
            with atomic_path(p) as tmp:
                r.steps.to_parquet(tmp, index=False)
    qp_set = None
    if export_dir is not None:
        qp_set = export_qp_set(export_dir, {c: loaded[c] for c in loaded}, every=export_every, scenario=sc,
                               variant=variant, tol=tol, plant=plant, model=model)
    from ..qp.problem import tolerance

    settings = {"scenario": sc.name, "scenario_config": sc.to_dict(), "variant": variant, "tol": tol,
                "tol_value": tolerance(tol), "plant": plant,
                "cycles": {c: {"duration_s": float(cyc.duration), "excerpt_s": cyc.provenance.get("excerpt_s")}
                           for c, cyc in loaded.items()},
                "backends": qp_backends, "reference": "ipopt (warm start)", "cpu": cpu,
                "sgm_shift_ms": SGM_SHIFT_S * 1e3, "qp_max_iter": QP_MAX_ITER, "ipopt_max_iter": IPOPT_MAX_ITER,
                "fairness": fairness_notes(tol, cpu),
                "failures_definition": "longest run of consecutive EMPC steps whose status is not 'optimal'",
                "timing_definition": "per EMPC step, first step (solver setup) excluded; step = whole EMPC step, "
                                     "solve = backend solve call; sgm = shifted geometric mean, shift 10 us"}
    return SolverComparison(rows=rows, runs=runs, settings=settings, qp_set=qp_set)


# ================================================================================================ QP test set
def export_qp_set(out_dir: str | Path, cycles: Mapping[str, Any], *, every: int = 10, backend: str = "osqp",
                  scenario: str | Any = "B", variant: str = "rti", tol: str | float = "mid",
                  plant: str = "surrogate", model: Any = None, reference_solver: str = "clarabel", reference_tol: str = "high"
                  ) -> dict[str, Any]:
    """Write the QPs the EMPC meets in closed loop as a qpsolvers/qpbenchmark test set.

    One run per cycle with ``backend`` wrapped in :class:`~lmpc.qp.wrappers.QPRecorder`; every ``every``-th QP
    is written by :func:`lmpc.studies.qpset.write_qp_set` as ``<cycle>_<index:05d>.npz`` (``P, q, G, h, A, b,
    lb, ub``, loadable with ``qpsolvers.Problem.load``), its reference solution (``reference_solver`` at
    ``reference_tol``, cold) and the loop's solution as ``solutions/<same name>.npz`` (``x``, ``x_loop``,
    ``objective``), and ``manifest.json`` (problem list with sizes, sha256, origin; versions).  The QPs are in
    the EMPC's scaled variables (the transcription's scaling).

    Returns
    -------
    dict
        The manifest.
    """
    from ..qp.problem import tolerance
    from .qpset import write_qp_set

    records = {}
    for cname, cyc in cycles.items():
        r = run_empc(cyc, scenario=scenario, backend=backend, variant=variant, tol=tol, plant=plant, model=model,
                     record_qps_every=every)
        records[cname] = r.qp_records
    origin = {"scenario": getattr(scenario, "name", scenario), "variant": variant, "backend": backend, "tol": tol,
              "tol_value": tolerance(tol), "plant": plant, "every": every,
              "cycles": {c: {"duration_s": float(v.duration), "excerpt_s": v.provenance.get("excerpt_s")}
                         for c, v in cycles.items()},
              "variables": "the EMPC's scaled sparse-QP variables (states, inputs, epigraph variables)"}
    return write_qp_set(out_dir, records, name="lmpc-empc-closed-loop", origin=origin,
                        reference_solver=reference_solver, reference_tol=reference_tol, versions=solver_versions())


# ================================================================================================ report
def _fmt(v: Any, nd: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        if not np.isfinite(v):
            return "nan"
        return f"{v:.{nd}f}"
    return str(v)


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(_fmt(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _markdown(cmp: SolverComparison, figures: Sequence[Path], root: Path | None) -> str:
    s = cmp.settings
    lines = ["# Closed-loop QP solver comparison (EMPC, scenario " + str(s["scenario"]) + ")", "",
             f"Variant `{s['variant']}`, tolerance preset `{s['tol']}` ({s['tol_value']:g}), plant "
             f"`{s['plant']}`, reference {s['reference']}.  Cycles: "
             + ", ".join(f"{c} ({v['duration_s']:.0f} s" + (f", excerpt {v['excerpt_s']}" if v["excerpt_s"] else "")
                         + ")" for c, v in s["cycles"].items()) + ".", ""]
    if s["plant"] == "surrogate":
        lines += ["> Surrogate plant: the loop is closed around the RNN itself (perfect airpath), not the paper's "
                  "hierarchical loop.", ""]
    lines += ["## Fairness", "", *(f"- {n}" for n in s["fairness"]), "", "## Tolerance mapping", ""]
    seen = []
    for r in cmp.rows:
        if r["backend"] not in seen:
            seen.append(r["backend"])
    lines.append(md_table(["backend", "tolerance options", "warm start"],
                           [[b, tolerance_mapping(b, s["tol"]), "yes" if supports_warm_start(b) else "no (cannot)"]
                            for b in seen]))
    for cname in s["cycles"]:
        rows = [r for r in cmp.rows if r["cycle"] == cname]
        lines += ["", f"## {cname}", "", "**Time per EMPC step [ms]** (first step excluded; sgm = shifted "
                  "geometric mean, shift 10 µs)", ""]
        tr = []
        for r in rows:
            if "error" in r:
                tr.append([r["backend"], "warm" if r["warm_start"] else "cold", r["error"][:60]] + [""] * 9)
                continue
            tr.append([r["backend"], "warm" if r["warm_start"] else "cold", r["solve_ms_p50"], r["solve_ms_p99"],
                       r["solve_ms_sgm"], r["step_ms_p50"], r["step_ms_p95"], r["step_ms_p99"], r["step_ms_max"],
                       r["step_ms_sgm"], r["first_step_ms"], r["iterations_mean"]])
        lines.append(md_table(["backend", "start", "solve p50", "solve p99", "solve sgm", "step p50", "step p95",
                                "step p99", "step max", "step sgm", "first step", "iter mean"], tr))
        lines += ["", "**Statuses, failures in series, metric deltas against IPOPT [%]**", ""]
        tr = []
        for r in rows:
            if "error" in r:
                continue
            d = r.get("metric_delta_vs_ipopt_pct") or {}
            tr.append([r["backend"], "warm" if r["warm_start"] else "cold", json.dumps(r["statuses"]),
                       r["non_optimal"], r["failures"], json.dumps(r["fallbacks"]) if r["fallbacks"] else "–",
                       *(_fmt(d.get(k), 4) for k in METRIC_KEYS), _fmt(r["closed_loop_cost"], 2)])
        lines.append(md_table(["backend", "start", "statuses", "non-optimal", "failures (series)", "fallbacks",
                                "Δ cum NOx", "Δ avg soot", "Δ peak soot", "Δ fuel", "closed-loop cost"], tr))
    if cmp.qp_set:
        q = cmp.qp_set
        lines += ["", "## QP test set", "",
                  f"{len(q['problems'])} problems ({q['format']}), every {q['origin']['every']}-th QP met by "
                  f"`{q['origin']['backend']}`; reference solutions by {q['reference']['solver']} "
                  f"(`{q['reference']['tol']}`); `manifest.json` lists them."]
    if figures:
        lines += ["", "## Figures", ""]
        for f in figures:
            rel = f.relative_to(root) if root is not None else f
            lines.append(f"![{f.stem}]({rel})")
    return "\n".join(lines) + "\n"


def plot_comparison(cmp: SolverComparison, out_dir: str | Path) -> list[Path]:
    """Draw the study's figures; return their paths.

    ECDF of the step time per backend (log x), box plots of solve and step times (log y) and the metric
    deltas against IPOPT (bars), one panel per cycle; and warm against cold p50.
    """
    from .plots import pyplot, save_figure

    plt = pyplot()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cycles = list(cmp.settings["cycles"])
    warm_runs = {c: [(b, r) for (b, w, cc), r in cmp.runs.items() if cc == c and w] for c in cycles}
    figs = []
    cmap = plt.get_cmap("tab10")
    names = sorted({b for (b, _, _) in cmp.runs}, key=lambda b: (b != "ipopt", b))
    color = {b: cmap(i % 10) for i, b in enumerate(names)}
    style = {b: "--" if b == "ipopt" else ("-" if i < 10 else ":") for i, b in enumerate(names)}
    # ECDF
    fig, axs = plt.subplots(1, len(cycles), figsize=(6.5 * len(cycles), 4.8), squeeze=False)
    for ax, c in zip(axs[0], cycles):
        for b, r in sorted(warm_runs[c], key=lambda t: names.index(t[0])):
            t = np.sort(np.asarray(r.steps["total_s"].iloc[1:], float) * 1e3)
            if t.size:
                ax.step(t, np.arange(1, t.size + 1) / t.size, where="post", color=color[b], lw=1.2, label=b,
                        ls=style[b])
        ax.set_xscale("log")
        ax.set_xlabel("EMPC step time [ms] (log)")
        ax.set_ylabel("share of steps")
        ax.set_title(f"{c}: ECDF of the step time (warm start)")
        ax.grid(True, which="both", alpha=0.3)
    axs[0][-1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    figs.append(save_figure(fig, out / "step_time_ecdf.png"))
    # box plots
    fig, axs = plt.subplots(2, len(cycles), figsize=(6.5 * len(cycles), 8), squeeze=False)
    for j, c in enumerate(cycles):
        runs = sorted(warm_runs[c], key=lambda t: names.index(t[0]))
        for i, (col, lab) in enumerate((("solve_s", "solve"), ("total_s", "whole step"))):
            ax = axs[i][j]
            data = [np.asarray(r.steps[col].iloc[1:], float) * 1e3 for _, r in runs]
            if data:
                ax.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
                ax.set_xticks(range(1, len(runs) + 1), [b.replace("qpsolvers:", "qps:") for b, _ in runs],
                              rotation=60, fontsize=7)
            ax.set_yscale("log")
            ax.set_ylabel(f"{lab} time [ms] (log)")
            ax.set_title(f"{c}: {lab} time per step (whiskers p1-p99)")
            ax.grid(True, which="both", axis="y", alpha=0.3)
    fig.tight_layout()
    figs.append(save_figure(fig, out / "step_time_box.png"))
    # metric deltas
    fig, axs = plt.subplots(1, len(cycles), figsize=(6.5 * len(cycles), 4.8), squeeze=False)
    for ax, c in zip(axs[0], cycles):
        rows = [r for r in cmp.rows if r["cycle"] == c and r["warm_start"] and r.get("metric_delta_vs_ipopt_pct")]
        rows = [r for r in rows if r["backend"] != "ipopt"]
        x = np.arange(len(rows))
        w = 0.8 / len(METRIC_KEYS)
        for k, key in enumerate(METRIC_KEYS):
            ax.bar(x + (k - (len(METRIC_KEYS) - 1) / 2) * w, [r["metric_delta_vs_ipopt_pct"][key] for r in rows], w,
                   label=key)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xticks(x, [r["backend"].replace("qpsolvers:", "qps:") for r in rows], rotation=60, fontsize=7)
        ax.set_ylabel("change against IPOPT [%]")
        ax.set_title(f"{c}: closed-loop metrics against IPOPT (warm)")
        ax.set_yscale("symlog", linthresh=1e-3)
        ax.grid(True, axis="y", alpha=0.3)
    axs[0][-1].legend(fontsize=7)
    fig.tight_layout()
    figs.append(save_figure(fig, out / "metric_delta.png"))
    # warm against cold
    fig, axs = plt.subplots(1, len(cycles), figsize=(6.5 * len(cycles), 4.5), squeeze=False)
    for ax, c in zip(axs[0], cycles):
        bs = [b for b in names if (b, True, c) in cmp.runs and (b, False, c) in cmp.runs]
        x = np.arange(len(bs))
        for off, warm, lab in ((-0.2, True, "warm"), (0.2, False, "cold")):
            ax.bar(x + off, [cmp.runs[(b, warm, c)].summary["solve_ms_p50"] for b in bs], 0.4, label=lab)
        ax.set_xticks(x, [b.replace("qpsolvers:", "qps:") for b in bs], rotation=60, fontsize=7)
        ax.set_yscale("log")
        ax.set_ylabel("solve time p50 [ms] (log)")
        ax.set_title(f"{c}: warm against cold start")
        ax.legend(fontsize=7)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    fig.tight_layout()
    figs.append(save_figure(fig, out / "warm_vs_cold.png"))
    return figs


def write_outputs(cmp: SolverComparison, out_dir: str | Path, figures: bool = True,
                  payload: dict[str, Any] | None = None) -> dict[str, Path]:
    """``solvers.json``, ``solvers.md`` and the figures in ``out_dir`` (atomic writes); returns their paths.

    ``solvers.json`` holds ``payload`` (default :meth:`SolverComparison.to_json`) with the output paths added
    as ``outputs`` (``payload`` is updated in place).
    """
    from ..io import write_json_atomic, write_text_atomic

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = plot_comparison(cmp, out / "figures") if figures else []
    paths = {"json": out / "solvers.json", "markdown": write_text_atomic(out / "solvers.md", cmp.markdown(figs, out))}
    for f in figs:
        paths[f.stem] = f
    payload = cmp.to_json() if payload is None else payload
    payload["outputs"] = {k: str(v) for k, v in paths.items()}
    write_json_atomic(paths["json"], payload)
    return paths

