r"""Baseline calibration of the open plant: the paper's look-up tables (set-points and feedforward).

The paper's baseline ("w/o EMPC") runs the airpath MPC on set-points read from steady-state look-up
tables of engine speed :math:`N_e` [rpm] and injected fuel :math:`w_{inj}` [mg/stroke]:

* set-point maps :math:`p_{im,trg}(N_e, w_{inj})` [kPa] and :math:`\chi_{egr,trg}(N_e, w_{inj})` [-];
* open-loop (feedforward) actuator maps :math:`u_{egr,ff}` [%] and :math:`u_{vgt,ff}` [%] that reach
  them at steady state (they also drive the plant when the RNN training data are generated).

The OEM's tables are proprietary; lmpc makes its own from the plant (:mod:`lmpc.engine.steady`) and the
EM-1 emissions (:mod:`lmpc.engine.emissions`, **ASSUMED**) by the steady-state optimisation below.  The
calibration is therefore itself an **assumption** of the project (a plausible Euro-5-like EGR
calibration), not data of a real engine.

Optimisation at one grid point
------------------------------
With :math:`u = (u_{egr}, u_{vgt})` and the steady state :math:`z^*(u; N_e, w_{inj})` of the plant,

.. math::

    \min_{u \in [0, 80]\times[20, 100]}\quad
        J(u) = \frac{p_{em} - p_{im}}{1\,\mathrm{kPa}} + r_{egr}\,(u_{egr} - u_{egr,ref})^2

    \text{s.t.}\quad \lambda_O \ge \lambda_{min},\qquad
        EI_{NOx} \le EI_{trg}(w_{inj}) = EI_{hi} + \Delta EI_{lo}\,e^{-w_{inj}/w_0}.

The first term is the pumping mean effective pressure: at fixed fuel it is the only term of the
plant's torque (spec 3.4.3) that the airpath changes while :math:`\lambda_O \ge 1`, so minimising it is
minimising brake-specific fuel consumption.  The second, small term keeps the EGR valve off its
saturation (the valve area peaks at 80.06 %, where its gain vanishes) and makes the problem well posed
where no EGR can flow (:math:`p_{em} \le p_{im}`).  The NOx target is stated as an emission index
[g/kg fuel]: it is defined at zero torque, where g/kWh is not, and :math:`e_{NOx} = EI \cdot BSFC`
turns the default :math:`EI_{hi} = 10` g/kg into about 2.1-2.6 g/kWh at mid and high load (a
Euro-5-like engine-out level), relaxed at low load by :math:`\Delta EI_{lo} e^{-w/w_0}`.

Where the feasible set is empty the point falls back to (mode 1) the lowest-NOx point (= the
maximum-EGR point) with :math:`\lambda_O \ge \lambda_{min}`, or (mode 2), when even that is empty, the
highest-:math:`\lambda_O` point.

Method: an exhaustive coarse search over an actuator grid (steady states warm-started along the grid)
selects the best point and the mode; SLSQP (scipy) refines it with forward-difference gradients of the
steady state; the refined point is accepted only if it is feasible and better.

Post-processing (smooth enough to linearise)
--------------------------------------------
The pointwise optima :math:`U^{opt}` switch active sets across the map and the objective is flat at
low load, so they are noisy.  ``smooth_sweeps`` Gauss-Seidel sweeps re-solve every grid point with the
neighbour term

.. math::  \beta\,\frac{1}{|\mathcal N|}\sum_{k\in\mathcal N} \Big\|\frac{u - u_k}{10\,\%}\Big\|^2

(:math:`\mathcal N` = the four grid neighbours, :math:`\beta` = ``smooth_beta`` [kPa]) added to the
objective and the **hard constraints kept**.  An optional 2-D Whittaker smoother
(:func:`whittaker_smooth_2d`, ``smooth_alpha``, default 0 because it can break the constraints) follows;
the set-point maps are then **recomputed** as the plant steady state at the final actuator positions,
so set-points and feedforward are consistent at every grid point.  :class:`CalibrationMaps`
interpolates the four maps with bicubic splines (C2 inside the grid).

Queries outside the grid are clipped to it (values held constant, gradients zero there); results are
clipped to the bounds (u_egr [0, 80] %, u_vgt [20, 100] %, chi_egr [0, 0.5], p_im > 0).

Data files: ``lmpc/engine/maps/calibration.npz`` with the manifest ``calibration.json`` (method, grid,
constraints, versions, SHA-256 of the npz), both written by ``lmpc/engine/maps/make_maps.py``.
"""

from __future__ import annotations

import functools
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError, ModelLoadError

log = logging.getLogger(__name__)

MAPS_DIR = Path(__file__).resolve().parent / "maps"
DATA_FILE = "calibration.npz"
MANIFEST_FILE = "calibration.json"
FORMAT_VERSION = 1

#: map names, units and output bounds
MAP_NAMES = ("p_im_kpa", "chi_egr", "u_egr", "u_vgt")
MAP_UNITS = {"p_im_kpa": "kPa", "chi_egr": "-", "u_egr": "%", "u_vgt": "%"}
MAP_BOUNDS = {"p_im_kpa": (50.0, 1000.0), "chi_egr": (0.0, 0.5), "u_egr": (0.0, 80.0),
              "u_vgt": (20.0, 100.0)}

ASSUMPTION = ("baseline calibration maps are made by lmpc from the open plant and the ASSUMED EM-1 "
              "emissions by a documented steady-state optimisation, not an OEM calibration")


# ===================================================================================================
# configuration


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of the calibration optimisation (defaults = the shipped maps).

    Attributes
    ----------
    n_grid : speeds [rpm] of the map grid.
    w_grid : fuel quantities [mg/stroke] of the map grid.
    u_egr_bounds, u_vgt_bounds : actuator bounds [%].
    lambda_min : lower bound on lambda_O at steady state (margin for transient dips).
    ei_nox_hi, ei_nox_lo, ei_nox_w0 : NOx target ``EI_trg(w) = ei_nox_hi + ei_nox_lo exp(-w/ei_nox_w0)``
        [g/kg, g/kg, mg].
    u_egr_ref, r_egr : EGR-valve regularisation: ``r_egr (u_egr - u_egr_ref)^2`` [kPa/%^2, %].
    coarse_egr, coarse_vgt : actuator grid of the coarse search [%].
    refine : run the SLSQP refine.
    fd_step : forward-difference step of the refine [%].
    smooth_beta : weight [kPa] of the neighbour term in the smoothing sweeps.
    smooth_sweeps : number of Gauss-Seidel smoothing sweeps over the grid.
    smooth_alpha : Whittaker post-smoothing weight (0 = none; it can break the constraints).
    """

    n_grid: tuple[float, ...] = tuple(float(n) for n in range(500, 2001, 100))
    w_grid: tuple[float, ...] = (1.0, 5.0, 10.0, 20.0, 30.0, 45.0, 60.0, 80.0, 100.0, 125.0, 150.0,
                                 175.0, 200.0, 225.0, 250.0)
    u_egr_bounds: tuple[float, float] = (0.0, 80.0)
    u_vgt_bounds: tuple[float, float] = (20.0, 100.0)
    lambda_min: float = 1.5
    ei_nox_hi: float = 10.0
    ei_nox_lo: float = 14.0
    ei_nox_w0: float = 25.0
    u_egr_ref: float = 60.0
    r_egr: float = 0.002
    coarse_egr: tuple[float, ...] = tuple(float(v) for v in np.arange(0.0, 80.01, 5.0))
    coarse_vgt: tuple[float, ...] = tuple(float(v) for v in np.arange(20.0, 100.01, 2.5))
    refine: bool = True
    fd_step: float = 0.02
    smooth_beta: float = 3.0
    smooth_sweeps: int = 3
    smooth_alpha: float = 0.0

    def __post_init__(self) -> None:
        for name in ("n_grid", "w_grid"):
            g = np.asarray(getattr(self, name), dtype=float)
            if g.ndim != 1 or g.size < 4 or not np.all(np.diff(g) > 0) or not np.all(np.isfinite(g)):
                raise ConfigurationError(f"CalibrationConfig.{name}: expected >= 4 increasing finite "
                                         f"values, got {getattr(self, name)!r}")
        if not 1.0 <= self.lambda_min <= 5.0:
            raise ConfigurationError(f"CalibrationConfig.lambda_min: expected in [1, 5], got {self.lambda_min}")
        if self.ei_nox_hi <= 0 or self.ei_nox_lo < 0 or self.ei_nox_w0 <= 0:
            raise ConfigurationError("CalibrationConfig: NOx target parameters must be positive")
        if self.smooth_alpha < 0:
            raise ConfigurationError(f"CalibrationConfig.smooth_alpha: expected >= 0, got {self.smooth_alpha}")

    def nox_target(self, w_inj):
        """NOx target :math:`EI_{trg}(w_{inj})` [g NOx (as NO2) per kg fuel]."""
        w = np.asarray(w_inj, dtype=float)
        return self.ei_nox_hi + self.ei_nox_lo * np.exp(-w / self.ei_nox_w0)

    def to_dict(self) -> dict[str, Any]:
        """Return the configuration as a JSON-ready dict (tuples as lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# ===================================================================================================
# one grid point


@dataclass
class PointResult:
    """Result of :func:`optimise_point`.

    Attributes
    ----------
    n_e, w_inj : operating point [rpm, mg/stroke]
    u_egr, u_vgt : optimal actuator positions [%]
    mode : 0 optimal (all constraints met), 1 NOx target unreachable (lowest NOx with
        lambda_O >= lambda_min), 2 lambda_min unreachable (highest lambda_O)
    objective : J at the solution; refined : whether SLSQP improved the coarse point
    outputs : plant outputs at the solution plus ``ei_nox_gkg``, ``nox_gkwh``, ``nox_ppm``
    x : plant state (warm start for neighbours)
    """

    n_e: float
    w_inj: float
    u_egr: float
    u_vgt: float
    mode: int
    objective: float
    refined: bool
    outputs: dict[str, float] = field(repr=False)
    x: np.ndarray = field(repr=False)


class _Evaluator:
    """Steady states and EM-1 at one operating point, memoised, warm-started."""

    def __init__(self, n_e: float, w_inj: float, cfg: CalibrationConfig, params=None) -> None:
        from .emissions import EM1

        self.n_e, self.w, self.cfg, self.params = float(n_e), float(w_inj), cfg, params
        self.em = EM1(brake_specific=True)
        self.cache: dict[tuple[float, float], tuple[dict[str, float], np.ndarray] | None] = {}
        self.x0: np.ndarray | None = None
        self.ei_trg = float(cfg.nox_target(self.w))

    def __call__(self, u_egr: float, u_vgt: float, x0: np.ndarray | None = None):
        from .steady import steady_state

        key = (round(float(u_egr), 10), round(float(u_vgt), 10))
        if key in self.cache:
            return self.cache[key]
        ss = steady_state(self.n_e, self.w, key[0], key[1], params=self.params,
                          x0=x0 if x0 is not None else self.x0, raise_on_failure=False)
        if not ss.converged:
            self.cache[key] = None
            return None
        out = dict(ss.outputs)
        e = self.em({k: np.asarray(out[k]) for k in ("W_f", "W_eo", "u_delta", "n_e", "X_Oim", "lambda_O",
                                                     "T_im", "M_e")})
        out["ei_nox_gkg"] = float(e["ei_nox_gkg"])
        out["nox_gkwh"] = float(e["nox_gkwh"])
        out["nox_ppm"] = float(e["nox_ppm"])
        out["soot_pct"] = float(e["soot_pct"])
        self.x0 = ss.x
        self.cache[key] = (out, ss.x)
        return self.cache[key]

    def objective(self, out: dict[str, float], u_egr: float) -> float:
        c = self.cfg
        return (out["p_em"] - out["p_im"]) / 1e3 + c.r_egr * (u_egr - c.u_egr_ref) ** 2

    def g_lambda(self, out: dict[str, float]) -> float:
        return out["lambda_O"] - self.cfg.lambda_min

    def g_nox(self, out: dict[str, float]) -> float:
        return math.log(self.ei_trg) - math.log(max(out["ei_nox_gkg"], 1e-12))


def _coarse(ev: _Evaluator) -> tuple[float, float, int]:
    c = ev.cfg
    E, V = np.asarray(c.coarse_egr), np.asarray(c.coarse_vgt)
    J = np.full((E.size, V.size), np.inf)
    gl = np.full_like(J, -np.inf)
    gn = np.full_like(J, -np.inf)
    row_start = None
    for i, e in enumerate(E):
        x0 = row_start
        for j, v in enumerate(V):
            r = ev(e, v, x0=x0)
            if r is None:
                continue
            out, x = r
            x0 = x
            if j == 0 or row_start is None:
                row_start = x
            J[i, j] = ev.objective(out, e)
            gl[i, j] = ev.g_lambda(out)
            gn[i, j] = ev.g_nox(out)
    if not np.any(np.isfinite(J)):
        raise ConfigurationError(f"calibration at n_e={ev.n_e}, w_inj={ev.w}: no converged steady state "
                                 "on the coarse actuator grid")
    feas = (gl >= 0) & (gn >= 0) & np.isfinite(J)
    if np.any(feas):
        k = np.argmin(np.where(feas, J, np.inf))
        mode = 0
    elif np.any((gl >= 0) & np.isfinite(J)):
        # lowest NOx (= most EGR) with lambda_O >= lambda_min; J breaks ties
        k = np.argmin(np.where((gl >= 0) & np.isfinite(J), -gn + 1e-4 * J, np.inf))
        mode = 1
    else:
        k = np.argmax(np.where(np.isfinite(J), gl, -np.inf))
        mode = 2
    ie, iv = np.unravel_index(k, J.shape)
    return float(E[ie]), float(V[iv]), mode


def _refine(ev: _Evaluator, u0: tuple[float, float], mode: int, prior: np.ndarray | None = None,
            beta: float = 0.0) -> tuple[float, float, bool]:
    """SLSQP on scaled actuators s = (u - lo)/(hi - lo) with forward-difference gradients.

    ``prior`` (k, 2) neighbour actuator values and ``beta`` add the smoothness term
    ``beta * mean_k |(u - prior_k)/10 %|^2`` [kPa] to the objective.
    """
    from scipy.optimize import minimize

    c = ev.cfg
    lo = np.array([c.u_egr_bounds[0], c.u_vgt_bounds[0]])
    span = np.array([c.u_egr_bounds[1], c.u_vgt_bounds[1]]) - lo
    h = c.fd_step / span

    def evaluate(s):
        u = lo + np.clip(s, 0.0, 1.0) * span
        r = ev(u[0], u[1])
        return None if r is None else r[0]

    def f_mode(out, s):
        u = lo + np.clip(s, 0, 1) * span
        reg = 0.0
        if prior is not None and beta > 0:
            reg = beta * float(np.mean(np.sum(((u[None, :] - prior) / 10.0) ** 2, axis=1)))
        if mode == 0:
            return ev.objective(out, u[0]) + reg
        if mode == 1:
            return -ev.g_nox(out) * 100.0 + 1e-2 * ev.objective(out, u[0]) + reg
        return -ev.g_lambda(out) * 100.0 + 1e-2 * ev.objective(out, u[0]) + reg

    def funcs(s):
        out = evaluate(s)
        if out is None:
            return None
        vals = [f_mode(out, s)]
        if mode <= 1:
            vals.append(ev.g_lambda(out))
        if mode == 0:
            vals.append(ev.g_nox(out))
        return np.array(vals)

    def jac(s):
        f0 = funcs(s)
        if f0 is None:
            return None, None
        Jm = np.zeros((f0.size, 2))
        for k in range(2):
            sp = s.copy()
            step = h[k] if s[k] + h[k] <= 1.0 else -h[k]
            sp[k] += step
            fk = funcs(sp)
            if fk is None:
                return f0, None
            Jm[:, k] = (fk - f0) / step
        return f0, Jm

    memo: dict[tuple, tuple] = {}

    def fj(s):
        key = tuple(np.round(s, 12))
        if key not in memo:
            memo[key] = jac(np.asarray(s, dtype=float))
        return memo[key]

    def obj(s):
        f0, _ = fj(s)
        return 1e6 if f0 is None else float(f0[0])

    def obj_grad(s):
        _, Jm = fj(s)
        return np.zeros(2) if Jm is None else Jm[0]

    cons = []
    for idx in range(1, {0: 3, 1: 2, 2: 1}[mode]):
        cons.append({"type": "ineq",
                     "fun": (lambda s, i=idx: -1.0 if fj(s)[0] is None else float(fj(s)[0][i])),
                     "jac": (lambda s, i=idx: np.zeros(2) if fj(s)[1] is None else fj(s)[1][i])})
    s0 = (np.asarray(u0) - lo) / span
    f_start = funcs(s0)
    if f_start is None:
        return u0[0], u0[1], False
    try:
        res = minimize(obj, s0, jac=obj_grad, method="SLSQP", bounds=[(0.0, 1.0)] * 2, constraints=cons,
                       options={"maxiter": 40, "ftol": 1e-7})
    except (ValueError, ArithmeticError):  # pragma: no cover - defensive
        return u0[0], u0[1], False
    s1 = np.clip(res.x, 0.0, 1.0)
    f_end = funcs(s1)
    if f_end is None or np.any(f_end[1:] < -1e-4) or f_end[0] > f_start[0]:
        return u0[0], u0[1], False
    u = lo + s1 * span
    return float(u[0]), float(u[1]), True


def optimise_point(n_e: float, w_inj: float, config: CalibrationConfig | None = None,
                   params=None, *, start: tuple[float, float, int] | None = None,
                   prior: np.ndarray | None = None) -> PointResult:
    r"""Solve the calibration problem (module docstring) at one operating point.

    Parameters
    ----------
    n_e : engine speed [rpm]; w_inj : injected fuel [mg/stroke].
    config : CalibrationConfig, optional (defaults = the shipped maps).
    params : EngineParams, optional.
    start : ``(u_egr, u_vgt, mode)``: skip the coarse search and refine from there (smoothing sweeps).
    prior : ``(k, 2)`` neighbour actuator values: adds the smoothness term
        ``config.smooth_beta * mean_k |(u - prior_k)/10 %|^2`` to the objective.

    Returns
    -------
    PointResult
        Without ``start``/``prior``: the deterministic pointwise optimum (coarse search + SLSQP
        refine), the ``u_egr_opt``/``u_vgt_opt`` arrays of the data file.
    """
    cfg = config or CalibrationConfig()
    ev = _Evaluator(n_e, w_inj, cfg, params)
    if start is None:
        ue, uv, mode = _coarse(ev)
    else:
        ue, uv, mode = float(start[0]), float(start[1]), int(start[2])
        if ev(ue, uv) is None:
            raise ConfigurationError(f"calibration at n_e={n_e}, w_inj={w_inj}: no steady state at the start "
                                     f"point u_egr={ue}, u_vgt={uv}")
    refined = False
    if cfg.refine:
        pr = None if prior is None else np.asarray(prior, dtype=float).reshape(-1, 2)
        ue, uv, refined = _refine(ev, (ue, uv), mode, pr, cfg.smooth_beta if pr is not None else 0.0)
    out, x = ev(ue, uv)
    return PointResult(n_e=float(n_e), w_inj=float(w_inj), u_egr=ue, u_vgt=uv, mode=mode,
                       objective=ev.objective(out, ue), refined=refined, outputs=out, x=x)


# ===================================================================================================
# the grid


def whittaker_smooth_2d(Z: np.ndarray, alpha: float) -> np.ndarray:
    r"""2-D Whittaker smoother: :math:`\arg\min_U \|U-Z\|^2 + \alpha(\|D_1 U\|^2 + \|U D_2^T\|^2)`.

    ``D_1``, ``D_2`` are second-difference operators along axis 0 and axis 1 (index spacing).
    """
    import scipy.sparse as sp
    from scipy.sparse.linalg import spsolve

    Z = np.asarray(Z, dtype=float)
    if alpha <= 0:
        return Z.copy()
    m, n = Z.shape

    def d2(k):
        return sp.diags([np.ones(k - 2), -2 * np.ones(k - 2), np.ones(k - 2)], [0, 1, 2], shape=(k - 2, k))

    D1, D2 = d2(m), d2(n)
    Im, In = sp.identity(m), sp.identity(n)
    P = sp.kron(D1.T @ D1, In) + sp.kron(Im, D2.T @ D2)
    A = (sp.identity(m * n) + alpha * P).tocsc()
    return spsolve(A, Z.ravel()).reshape(m, n)


def _steady_at(n_e: float, w: float, u_egr: float, u_vgt: float, x0, params=None):
    from .emissions import EM1
    from .steady import steady_state

    ss = steady_state(n_e, w, u_egr, u_vgt, params=params, x0=x0, raise_on_failure=True)
    out = dict(ss.outputs)
    e = EM1(brake_specific=True)({k: np.asarray(out[k]) for k in ("W_f", "W_eo", "u_delta", "n_e", "X_Oim",
                                                                  "lambda_O", "T_im", "M_e")})
    for k in ("ei_nox_gkg", "nox_gkwh", "nox_ppm", "soot_pct"):
        out[k] = float(e[k])
    return out, ss.x


#: per-grid-point quantities stored in the data file (besides the four maps)
EXTRA_FIELDS = ("lambda_O", "M_e", "dp_kpa", "ei_nox_gkg", "nox_gkwh", "nox_ppm", "soot_pct", "W_c")


def generate_calibration(config: CalibrationConfig | None = None, params=None, *,
                         progress: bool = False) -> dict[str, np.ndarray]:
    """Run the calibration over the grid: pointwise optimum, smoothing, steady states at the result.

    Returns a dict of arrays (grid, the four maps, raw optima, modes and :data:`EXTRA_FIELDS` at the
    stored actuator positions), the content of ``calibration.npz``.
    """
    cfg = config or CalibrationConfig()
    N, W = np.asarray(cfg.n_grid), np.asarray(cfg.w_grid)
    shape = (N.size, W.size)
    ue_opt, uv_opt = np.zeros(shape), np.zeros(shape)
    mode, refined = np.zeros(shape, dtype=np.int8), np.zeros(shape, dtype=bool)
    for i, n in enumerate(N):
        for j, w in enumerate(W):
            r = optimise_point(n, w, cfg, params)
            ue_opt[i, j], uv_opt[i, j], mode[i, j], refined[i, j] = r.u_egr, r.u_vgt, r.mode, r.refined
        if progress:
            log.info("calibration: n_e = %.0f rpm done (modes %s)", n, np.bincount(mode[i], minlength=3))
    ue, uv = ue_opt.copy(), uv_opt.copy()
    for sweep in range(cfg.smooth_sweeps):
        for i, n in enumerate(N):
            for j, w in enumerate(W):
                nb = [(i + di, j + dj) for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1))
                      if 0 <= i + di < N.size and 0 <= j + dj < W.size]
                prior = np.array([[ue[a, b], uv[a, b]] for a, b in nb])
                r = optimise_point(n, w, cfg, params, start=(ue[i, j], uv[i, j], int(mode[i, j])),
                                   prior=prior)
                ue[i, j], uv[i, j] = r.u_egr, r.u_vgt
        if progress:
            log.info("calibration: smoothing sweep %d/%d done", sweep + 1, cfg.smooth_sweeps)
    lo_e, hi_e = cfg.u_egr_bounds
    lo_v, hi_v = cfg.u_vgt_bounds
    ue = np.clip(whittaker_smooth_2d(ue, cfg.smooth_alpha), lo_e, hi_e)
    uv = np.clip(whittaker_smooth_2d(uv, cfg.smooth_alpha), lo_v, hi_v)
    data: dict[str, np.ndarray] = {"n_grid": N, "w_grid": W, "u_egr": ue, "u_vgt": uv,
                                   "u_egr_opt": ue_opt, "u_vgt_opt": uv_opt, "mode": mode,
                                   "refined": refined}
    p_im, chi = np.zeros(shape), np.zeros(shape)
    extra = {k: np.zeros(shape) for k in EXTRA_FIELDS}
    for i, n in enumerate(N):
        x0 = None
        for j, w in enumerate(W):
            out, x0 = _steady_at(n, w, ue[i, j], uv[i, j], x0, params)
            p_im[i, j] = out["p_im"] / 1e3
            chi[i, j] = out["x_egr"]
            out["dp_kpa"] = (out["p_em"] - out["p_im"]) / 1e3
            for k in EXTRA_FIELDS:
                extra[k][i, j] = out[k]
    data["p_im_kpa"], data["chi_egr"] = p_im, chi
    data.update(extra)
    return data


# ===================================================================================================
# loading and interpolation


def _clip_query(n_e, w_inj, N: np.ndarray, W: np.ndarray):
    n = np.asarray(n_e, dtype=float)
    w = np.asarray(w_inj, dtype=float)
    try:
        n, w = np.broadcast_arrays(n, w)
    except ValueError:
        raise ConfigurationError(f"n_e and w_inj do not broadcast: shapes {np.shape(n_e)} and "
                                 f"{np.shape(w_inj)}") from None
    if not (np.all(np.isfinite(n)) and np.all(np.isfinite(w))):
        raise ConfigurationError("n_e and w_inj must be finite")
    nc = np.clip(n, N[0], N[-1])
    wc = np.clip(w, W[0], W[-1])
    return nc, wc, (nc != n), (wc != w)


class CalibrationMaps:
    r"""The baseline look-up tables: set-points and feedforward actuator positions over (N_e, w_inj).

    Each map is a bicubic interpolating spline (``scipy.interpolate.RectBivariateSpline``, C2) of the
    grid values.  Queries are vectorised (broadcast ``n_e`` [rpm] against ``w_inj`` [mg/stroke]);
    queries outside the grid are clipped to it (held constant, zero gradient); results are clipped to
    :data:`MAP_BOUNDS`.

    Parameters
    ----------
    data : dict of arrays as returned by :func:`generate_calibration` (or loaded from the npz).
    manifest : the JSON manifest (optional, informational).
    """

    def __init__(self, data: dict[str, np.ndarray], manifest: dict[str, Any] | None = None) -> None:
        from scipy.interpolate import RectBivariateSpline

        missing = [k for k in ("n_grid", "w_grid", *MAP_NAMES) if k not in data]
        if missing:
            raise ModelLoadError(f"calibration data lack the arrays {missing}")
        self.n_grid = np.asarray(data["n_grid"], dtype=float)
        self.w_grid = np.asarray(data["w_grid"], dtype=float)
        self.data = {k: np.asarray(v) for k, v in data.items()}
        self.manifest = manifest or {}
        shape = (self.n_grid.size, self.w_grid.size)
        self._spl = {}
        for name in MAP_NAMES:
            z = np.asarray(data[name], dtype=float)
            if z.shape != shape or not np.all(np.isfinite(z)):
                raise ModelLoadError(f"calibration map {name!r}: expected finite values of shape {shape}, "
                                     f"got shape {z.shape}")
            self._spl[name] = RectBivariateSpline(self.n_grid, self.w_grid, z, kx=3, ky=3, s=0)

    def __repr__(self) -> str:
        return (f"CalibrationMaps(n_e {self.n_grid[0]:.0f}-{self.n_grid[-1]:.0f} rpm x {self.n_grid.size}, "
                f"w_inj {self.w_grid[0]:g}-{self.w_grid[-1]:g} mg x {self.w_grid.size})")

    def evaluate(self, name: str, n_e, w_inj) -> np.ndarray:
        """One map (``'p_im_kpa'``, ``'chi_egr'``, ``'u_egr'``, ``'u_vgt'``) at the query points."""
        if name not in self._spl:
            raise ConfigurationError(f"map name: expected one of {MAP_NAMES}, got {name!r}")
        n, w, _, _ = _clip_query(n_e, w_inj, self.n_grid, self.w_grid)
        v = self._spl[name].ev(n.ravel(), w.ravel()).reshape(n.shape)
        lo, hi = MAP_BOUNDS[name]
        v = np.clip(v, lo, hi)
        return v if v.ndim else v[()]

    def gradient(self, name: str, n_e, w_inj) -> tuple[np.ndarray, np.ndarray]:
        """Partial derivatives ``(d map/d n_e [unit/rpm], d map/d w_inj [unit/mg])`` of the spline.

        Zero along an axis where the query was clipped to the grid (the map is held constant there).
        Bound clipping of the values is not differentiated.
        """
        if name not in self._spl:
            raise ConfigurationError(f"map name: expected one of {MAP_NAMES}, got {name!r}")
        n, w, cn, cw = _clip_query(n_e, w_inj, self.n_grid, self.w_grid)
        s = self._spl[name]
        dn = s.ev(n.ravel(), w.ravel(), dx=1).reshape(n.shape)
        dw = s.ev(n.ravel(), w.ravel(), dy=1).reshape(n.shape)
        dn = np.where(cn, 0.0, dn)
        dw = np.where(cw, 0.0, dw)
        return (dn if dn.ndim else dn[()]), (dw if dw.ndim else dw[()])

    def setpoints(self, n_e, w_inj) -> tuple[np.ndarray, np.ndarray]:
        """Set-points ``(p_im_trg [kPa], chi_egr_trg [-])`` of the baseline ("w/o EMPC")."""
        return self.evaluate("p_im_kpa", n_e, w_inj), self.evaluate("chi_egr", n_e, w_inj)

    def actuators(self, n_e, w_inj) -> tuple[np.ndarray, np.ndarray]:
        """Feedforward actuator positions ``(u_egr [%], u_vgt [%])`` that reach the set-points."""
        return self.evaluate("u_egr", n_e, w_inj), self.evaluate("u_vgt", n_e, w_inj)

    def plot(self, path: str | Path | None = None, *, extra: Sequence[str] = ()):
        """Contour plots of the four maps (see :func:`plot_maps`)."""
        return plot_maps(self, path, extra=extra)


def plot_maps(maps: CalibrationMaps, path: str | Path | None = None, *, extra: Sequence[str] = (),
              resolution: int = 121):
    """Draw the four maps (and optionally stored grid fields in ``extra``) as filled contour plots.

    Matplotlib is imported here (the ``plot`` extra).  Grid points are marked.  Returns the figure;
    with ``path`` it is also saved (PNG, atomically).
    """
    try:
        import matplotlib

        if path is not None:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - depends on the install
        from ..errors import SolverNotFound

        raise SolverNotFound("plot_maps needs matplotlib: pip install 'diesel-lmpc[plot]'") from exc
    names = list(MAP_NAMES) + list(extra)
    ncol = 2 if len(names) <= 4 else 3
    nrow = int(math.ceil(len(names) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 4.0 * nrow), squeeze=False)
    n = np.linspace(maps.n_grid[0], maps.n_grid[-1], resolution)
    w = np.linspace(maps.w_grid[0], maps.w_grid[-1], resolution)
    Ng, Wg = np.meshgrid(n, w, indexing="ij")
    titles = {"p_im_kpa": "p_im_trg [kPa]", "chi_egr": "chi_egr_trg [-]", "u_egr": "u_egr_ff [%]",
              "u_vgt": "u_vgt_ff [%] (100 = open)"}
    for ax, name in zip(axes.ravel(), names):
        if name in MAP_NAMES:
            Z = maps.evaluate(name, Ng, Wg)
            cs = ax.contourf(Ng, Wg, Z, levels=20, cmap="viridis")
            ax.contour(Ng, Wg, Z, levels=10, colors="k", linewidths=0.4)
        else:
            Z = maps.data[name]
            Gn, Gw = np.meshgrid(maps.n_grid, maps.w_grid, indexing="ij")
            cs = ax.contourf(Gn, Gw, Z, levels=20, cmap="magma")
        fig.colorbar(cs, ax=ax)
        Gn, Gw = np.meshgrid(maps.n_grid, maps.w_grid, indexing="ij")
        ax.plot(Gn.ravel(), Gw.ravel(), ".", color="w", ms=2)
        ax.set_title(titles.get(name, name))
        ax.set_xlabel("N_e [rpm]")
        ax.set_ylabel("w_inj [mg/stroke]")
    for ax in axes.ravel()[len(names):]:
        ax.set_visible(False)
    fig.suptitle("lmpc baseline calibration (ASSUMED: made from the open plant + EM-1)")
    fig.tight_layout()
    if path is not None:
        from ..io import write_atomic

        write_atomic(path, lambda p: fig.savefig(p, dpi=110, format="png"))
    return fig


# ===================================================================================================
# files


def load_npz_checked(directory: Path, data_file: str, manifest_file: str, what: str
                     ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load ``data_file`` and check its SHA-256 against ``manifest_file`` (both in ``directory``).

    Raises
    ------
    ModelLoadError
        Missing file, unreadable manifest or data, or hash mismatch; the message says how to
        regenerate (``python -m lmpc.engine.maps.make_maps``).
    """
    from ..io import sha256_file

    hint = "regenerate with 'python -m lmpc.engine.maps.make_maps'"
    dpath, mpath = Path(directory) / data_file, Path(directory) / manifest_file
    for p in (dpath, mpath):
        if not p.is_file():
            raise ModelLoadError(f"{what}: file {p} is missing; {hint}")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"{what}: manifest {mpath} is not valid JSON ({exc}); {hint}") from None
    expected = (manifest.get("files", {}).get(data_file, {}) or {}).get("sha256")
    if not expected:
        raise ModelLoadError(f"{what}: manifest {mpath} has no sha256 for {data_file}; {hint}")
    actual = sha256_file(dpath)
    if actual != expected:
        raise ModelLoadError(f"{what}: {dpath} does not match its manifest (sha256 {actual[:12]}..., "
                             f"expected {expected[:12]}...): the file is corrupt or was changed; {hint}")
    try:
        with np.load(dpath, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ModelLoadError(f"{what}: cannot read {dpath} ({exc}); {hint}") from None
    return data, manifest


def load_maps(directory: str | Path | None = None) -> CalibrationMaps:
    """Load the calibration maps from ``directory`` (default: the shipped ``lmpc/engine/maps``)."""
    data, manifest = load_npz_checked(Path(directory) if directory else MAPS_DIR, DATA_FILE, MANIFEST_FILE,
                                      "calibration maps")
    return CalibrationMaps(data, manifest)


@functools.lru_cache(maxsize=1)
def default_maps() -> CalibrationMaps:
    """Return the shipped calibration maps (loaded once, cached)."""
    return load_maps()
