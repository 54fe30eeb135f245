r"""The economic MPC (EMPC) of NOx and soot: paper §III, one OCP, four solution variants.

Prediction model
----------------
The control-oriented RNN :math:`x_{k+1} = f_\mathrm{RNN}(x_k, u_k, d_k)` with the state
:math:`x = [\mathrm{NOx}\ \mathrm{[ppm]},\ \mathrm{Soot}\ [\%]]`, the controls
:math:`u = [p_{im}^{adj}\ \mathrm{[kPa]},\ \chi_{egr}^{adj}\ [-],\ w_{inj}^{adj}\ \mathrm{[mg/stroke]}]` (the
set-points handed to the airpath MPC and the fuel command) and the measured input :math:`d = N_e` [rpm].

Rate-based formulation (paper eqs. "rate-based RNN model" and "extended system")
-------------------------------------------------------------------------------
The paper writes the model in increments, :math:`\Delta x_{k+1} = f(x_k, u_k) - x_k`, on the augmented state
:math:`x^{ext}_{j|k} = [\Delta x_{j|k};\ x_{j-1|k};\ u_{j-1|k}]` with the decision variables
:math:`\Delta u_{j|k}` and :math:`u_{j|k} = u_{j-1|k} + \Delta u_{j|k}`, started from the **measured**
:math:`x_k` (so :math:`x_{0|k} = x_k`) and the last applied input :math:`u_{-1|k} = u_{k-1}`.  Substituting
:math:`x_{j|k} = x_{j-1|k} + \Delta x_{j|k}` shows that this is exactly the positional recursion
:math:`x_{j+1|k} = f(x_{j|k}, u_{j|k})` from :math:`x_{0|k} = x_k`, with :math:`\Delta u` as the decision
variable, i.e. the OCP's **positional form with the rate penalty** :math:`\Delta u^\top R \Delta u` and
:math:`u_{-1} = u_\text{prev}` (a bijective change of variables :math:`u \leftrightarrow \Delta u`; the
optima coincide).  This is the default ``form="positional"``.  ``form="velocity"`` is an lmpc option: the
QP core's bias-corrected velocity form
:math:`x_{j+1} - x_j = f(x_j, u_j) - f(x_{j-1}, u_{j-1})` from the measured :math:`x_{k-1}, u_{k-1}`, i.e. the
positional model plus the constant bias :math:`b = x_k - f(x_{k-1}, u_{k-1})` (offset-free prediction under
RNN/plant mismatch; not the paper's equation).

Optimal control problem (paper eq. "modified emission MPC")
-----------------------------------------------------------
.. math::

    \min_{\Delta u,\ \varepsilon}\ \sum_{j=0}^{N-1}\Big[\alpha (p^{trg}_j - p^{adj}_j)^2
        + \beta(\chi^{trg}_j - \chi^{adj}_j)^2 + \gamma\,|w^{trg}_j - w^{adj}_j|
        + \Delta u_j^\top R\,\Delta u_j\Big]
      + \sum_{j=1}^{N}\Big[\eta\,|\mathrm{NOx}_j| + \zeta\,\varepsilon_j\Big]

    \text{s.t.}\quad x_0 = x_k,\quad x_{j+1} = f(x_j, u_j, N_{e,j}),\quad u_j = u_{j-1} + \Delta u_j,

    \mathrm{Soot}_j \le \mathrm{Soot}^{lim} + \varepsilon_j,\ \varepsilon_j \ge 0\ (j = 1..N),\qquad
    0.9\,w^{trg}_j \le w^{adj}_j \le w^{trg}_j\ (j = 0..N-1),

    \text{(lmpc)}\quad \max(p_{\min}, p^{trg}_j - b^-_p) \le p^{adj}_j \le \min(p_{\max}, p^{trg}_j + b^+_p),\quad
    \max(\chi_{\min}, \chi^{trg}_j - b^-_\chi) \le \chi^{adj}_j \le \min(\chi_{\max}, \chi^{trg}_j + b^+_\chi).

The fuel, NOx and slack terms are 1-norms (the fuel deviation and NOx enter through LP epigraphs
:math:`t \ge \pm e`; the slack is non-negative so :math:`\zeta\varepsilon` is its 1-norm).  The paper's sum
runs over :math:`j = 0..N`; terms in :math:`x_0` are constants (measured) and :math:`u_N` does not exist, so
the input terms run over the N moves and the state terms over the N predicted states.  Without a soot limit
(scenarios A, B) the soft constraint and its slack are left out.  The targets :math:`p^{trg}, \chi^{trg}` are
the calibration maps at :math:`(N_e, w^{trg})`; :math:`N_e` and :math:`w^{trg}` over the horizon are held at
their current values (default) or previewed from the cycle (``preview=True``).  The bands around the map
targets and the reachable ranges are lmpc choices (the paper gives none): the RNN was identified on
set-points near the maps, so the EMPC should not ask it to extrapolate far away, and the airpath can only
track reachable set-points.

Units
-----
All signals in the engineering units above; the weights are per unit: :math:`\alpha` per kPa²,
:math:`\beta` per (EGR fraction)², :math:`\gamma` per mg/stroke, :math:`\eta` per ppm, :math:`\zeta` per %
soot, ``R`` per (kPa², -², mg²).  The sparse QP is solved in normalised units (the model's signal nominal
values), so the weights do not affect its conditioning.

Solution variants (the same :class:`~lmpc.ocp.OCP`)
---------------------------------------------------
:class:`EconomicMPC` is this OCP (:func:`build_empc_ocp`) solved by one generic controller,
:attr:`EconomicMPC.controller`: a :class:`lmpc.mpc.LinearizedMPC` for ``lti``/``rti``/``sqp`` (any QP backend,
the sparse transcription in normalised units) or a :class:`lmpc.nmpc.NMPC` for ``ipopt``.  The expansion
trajectory, the linearization, the QP update and solve, the SQP line search, the velocity-form bias, the
slack read-out and the fallbacks are that controller's; the EMPC adds the map targets and input bounds of
each step, the measurement (the RNN state and, with the airpath lags, the measured ``p_im``/``chi_egr``), the
reachable-set projection of the applied set-points (:meth:`lmpc.mpc.LinearizedMPC.set_applied_input` tells
the controller what was applied) and ``info``.

``lti``
    linearised once per step at the current point :math:`(x_k, u_{k-1}, N_{e,k})`, the same
    :math:`(A, B, c)` for every stage; one QP.
``rti`` (default)
    real-time iteration: linearised along the previous plan shifted by one step (the first state replaced
    by the measurement; on the first step the measured state held over the horizon, ``cold_start="hold"``);
    one QP per step.
``sqp``
    QPs iterated from the shifted plan; each QP step is accepted with a backtracking line search on the
    exact nonlinear cost of the rolled-out input sequence (dynamics satisfied, minimal slacks); stops
    when the step is below ``sqp_tol`` (normalised units) or after ``sqp_max_iter`` QPs.
``ipopt``
    the full nonlinear MPC of the same OCP by IPOPT (:class:`lmpc.nmpc.NMPC`), the paper's solver.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..mpc import LinearizedMPC
from ..ocp import OCP, Affine, Param
from .base import ControlStep, check_fallback

__all__ = ["EMPCConfig", "EconomicMPC", "build_empc_ocp", "prediction_model", "paper_cost", "VARIANTS", "EMPC_INPUTS",
           "EMPC_MAX_ITER"]

VARIANTS = ("lti", "rti", "sqp", "ipopt")
EMPC_INPUTS = ("p_im_kpa", "chi_egr", "w_inj_mg")
_FORMS = ("positional", "velocity")
EMPC_MAX_ITER = 5000


@dataclass
class EMPCConfig:
    r"""Weights, limits and solver settings of the EMPC (see the module docstring for the formulation).

    Attributes
    ----------
    alpha, beta : float
        Tracking weights of :math:`p_{im}` [1/kPa²] and :math:`\chi_{egr}` [1/(-)²].
    gamma : float
        1-norm weight of the fuel deviation :math:`w^{trg} - w^{adj}` [1/mg].
    eta : float
        1-norm weight of predicted NOx [1/ppm].
    zeta : float
        Linear weight of the soot slack [1/%].
    R : sequence of 3 floats
        Diagonal rate penalty on :math:`\Delta u = (\Delta p_{im}, \Delta\chi, \Delta w)` [1/kPa², 1/-², 1/mg²].
    soot_limit : float or None
        :math:`\mathrm{Soot}^{lim}` [%]; ``None`` = no soot constraint (scenarios A, B).
    N : int
        Horizon (moves); ``dt`` the EMPC sample time [s] (must match the RNN's).
    fuel_min_fraction : float
        Lower fuel bound as a fraction of :math:`w^{trg}` (paper: 0.9).
    p_im_band_kpa, chi_band : (below, above)
        Allowed deviation of the adjusted set-points from the map targets (lmpc choice).
    p_im_range_kpa, chi_range : (min, max)
        Reachable set-point ranges (lmpc choice; plant spec §5.5).
    reachable_set : bool
        Project the applied set-points :math:`(p^{adj}_{im}, \chi^{adj})` onto the airpath's reachable set at
        the current :math:`(N_e, w^{trg})` (:mod:`lmpc.engine.reachable`: steady states of the plant over the
        actuator box, stored with the calibration maps), so the airpath is only asked for set-points it can
        reach; ``info["reachable_projected"]`` records a move.
    p_im_floor_kpa : float
        The adjusted :math:`p_{im}` is never lowered below :math:`\min(p^{trg}, p_{floor})` (lmpc choice): near
        idle and motoring the map targets sit at the lowest pressure the open turbine reaches, a request below
        it is unreachable and makes the airpath MPC wind its actuators away (seen on the WHTC).
    du_max : sequence of 3 floats or None
        Optional hard rate bounds :math:`|\Delta u| \le \Delta u_{\max}` per EMPC step.
    form : {"positional", "velocity"}
        ``positional`` is the paper's rate-based model; ``velocity`` the bias-corrected lmpc option.
    airpath_lag_s : (tau_p_im, tau_chi) [s] or None
        Airpath-aware prediction (lmpc; default on): the RNN, identified on *measured* intake pressure and
        EGR rate, is fed the values the airpath reaches, predicted as first-order lags of the set-points
        with these time constants and started from the measured ``p_im_kpa``, ``chi_egr``
        (:class:`lmpc.models.InputLagModel`; the state becomes ``[NOx, soot, p_im, chi_egr]``).  ``None`` is
        the paper's model, the set-points fed to the RNN as if the airpath tracked them at once (``[]`` in a
        scenario file, as TOML has no null).  The
        defaults were chosen by :func:`lmpc.studies.diagnostics.airpath_lag_study` (the 1-s prediction error
        of soot along a WHTC closed loop) -- see docs/empc.md.
    preview : bool
        Preview :math:`N_e` and :math:`w^{trg}` from the cycle (``references["preview"]``) instead of holding.
    variant : {"lti", "rti", "sqp", "ipopt"}
    solver : str
        QP backend name (``lmpc.qp.backends.make_solver``).
    solver_options : dict
        Options of the backend (default: tol 1e-4, at most :data:`EMPC_MAX_ITER` = 5000 iterations: with the
        soot limit's slack OSQP needs more than the QP core's 1000 on 2-4 % of the WHTC steps, and a stop there
        applies the fallback, resets the warm start and makes the closed loop depend on the last digits of the
        limit; see docs/empc.md).
    sqp_max_iter, sqp_tol : int, float
        SQP stopping rule (step size in normalised units).
    ipopt_options : dict
        Options of :class:`lmpc.nmpc.NMPC` (``tol``, ``max_iter``, ...).
    fallback : {"shift", "hold", "raise"}
    accept_inaccurate : bool
        Apply a QP solution of status ``inaccurate`` (recorded as such) instead of falling back.
    """

    alpha: float = 1e-3
    beta: float = 50.0
    gamma: float = 5.0
    eta: float = 0.01
    zeta: float = 100.0
    R: Sequence[float] = (1e-3, 10.0, 0.01)
    soot_limit: float | None = None
    N: int = 10
    dt: float = 0.1
    fuel_min_fraction: float = 0.9
    p_im_band_kpa: Sequence[float] = (40.0, 40.0)
    chi_band: Sequence[float] = (0.15, 0.15)
    p_im_range_kpa: Sequence[float] = (100.0, 350.0)
    chi_range: Sequence[float] = (0.0, 0.5)
    p_im_floor_kpa: float = 110.0
    du_max: Sequence[float] | None = None
    form: str = "positional"
    airpath_lag_s: Sequence[float] | None = (2.0, 0.1)
    preview: bool = False
    variant: str = "rti"
    solver: str = "osqp"
    solver_options: dict[str, Any] = field(default_factory=dict)
    sqp_max_iter: int = 10
    sqp_tol: float = 1e-4
    ipopt_options: dict[str, Any] = field(default_factory=dict)
    fallback: str = "shift"
    accept_inaccurate: bool = True
    reachable_set: bool = True

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "gamma", "eta", "zeta"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and np.isfinite(v) and v >= 0):
                raise ConfigurationError(f"EMPC weight {name!r} must be a finite number >= 0, got {v!r}")
        self.R = tuple(float(r) for r in np.asarray(self.R, dtype=float).reshape(-1))
        if len(self.R) != 3 or min(self.R) < 0 or not all(np.isfinite(self.R)):
            raise ConfigurationError(f"EMPC R must be 3 finite values >= 0 (p_im, chi, w_inj), got {self.R!r}")
        if self.soot_limit is not None and not (np.isfinite(self.soot_limit) and self.soot_limit > 0):
            raise ConfigurationError(f"soot_limit must be > 0 or None, got {self.soot_limit!r}")
        if self.soot_limit is not None and self.zeta <= 0:
            raise ConfigurationError("a soot limit needs a slack weight zeta > 0")
        if not (isinstance(self.N, int) and self.N >= 1):
            raise ConfigurationError(f"EMPC horizon N must be an integer >= 1, got {self.N!r}")
        if not (0.0 <= self.fuel_min_fraction <= 1.0):
            raise ConfigurationError(f"fuel_min_fraction must be in [0, 1], got {self.fuel_min_fraction!r}")
        if not (isinstance(self.p_im_floor_kpa, int | float) and np.isfinite(self.p_im_floor_kpa)):
            raise ConfigurationError(f"p_im_floor_kpa must be a finite number, got {self.p_im_floor_kpa!r}")
        for name in ("p_im_band_kpa", "chi_band", "p_im_range_kpa", "chi_range"):
            v = tuple(float(a) for a in getattr(self, name))
            if len(v) != 2 or not all(np.isfinite(v)):
                raise ConfigurationError(f"{name} must be two finite numbers, got {getattr(self, name)!r}")
            if name.endswith("band") or name.endswith("band_kpa"):
                if min(v) < 0:
                    raise ConfigurationError(f"{name} must be >= 0 (below, above), got {v}")
            elif v[0] >= v[1]:
                raise ConfigurationError(f"{name} must be (min, max) with min < max, got {v}")
            setattr(self, name, v)
        if self.du_max is not None:
            d = tuple(float(a) for a in np.asarray(self.du_max, dtype=float).reshape(-1))
            if len(d) != 3 or min(d) <= 0:
                raise ConfigurationError(f"du_max must be 3 values > 0 or None, got {self.du_max!r}")
            self.du_max = d
        if self.airpath_lag_s is not None and np.size(self.airpath_lag_s) == 0:
            self.airpath_lag_s = None            # [] in a TOML file (which has no null): the paper's model
        if self.airpath_lag_s is not None:
            lag = tuple(float(a) for a in np.asarray(self.airpath_lag_s, dtype=float).reshape(-1))
            if len(lag) != 2 or not all(np.isfinite(lag)) or min(lag) < 0:
                raise ConfigurationError(f"airpath_lag_s must be two time constants >= 0 [s] (p_im, chi_egr) or "
                                         f"None, got {self.airpath_lag_s!r}")
            self.airpath_lag_s = lag
        if self.form not in _FORMS:
            raise ConfigurationError(f"form must be one of {_FORMS}, got {self.form!r}")
        if self.variant not in VARIANTS:
            raise ConfigurationError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
        check_fallback(self.fallback)
        if not isinstance(self.ipopt_options, dict) or not isinstance(self.solver_options, dict):
            raise ConfigurationError(f"ipopt_options and solver_options must be tables (dicts), got "
                                     f"{type(self.ipopt_options).__name__}, {type(self.solver_options).__name__}")
        bad = sorted(set(self.ipopt_options) - set(_NMPC_OPTIONS))
        if bad:
            raise ConfigurationError(f"unknown ipopt_options {bad}; expected {list(_NMPC_OPTIONS)} (IPOPT's own "
                                     "options go into ipopt_options.options)")
        if not (isinstance(self.sqp_max_iter, int) and self.sqp_max_iter >= 1):
            raise ConfigurationError(f"sqp_max_iter must be an integer >= 1, got {self.sqp_max_iter!r}")

    def to_dict(self) -> dict[str, Any]:
        """Return the settings as a plain dict (tuples as lists), e.g. for a run's JSON record."""
        d = asdict(self)
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in d.items()}

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Return the names of the settings (the dataclass fields, in their order)."""
        return tuple(f.name for f in fields(cls))

    def replace(self, **changes: Any) -> EMPCConfig:
        """Return a copy with ``changes`` applied (validated); an unknown name is a ConfigurationError."""
        unknown = set(changes) - set(self.field_names())
        if unknown:
            raise ConfigurationError(f"unknown EMPC option(s) {sorted(unknown)}; known: {list(self.field_names())}")
        d = asdict(self)
        d.update(changes)
        return EMPCConfig(**d)


#: keyword arguments of lmpc.nmpc.NMPC that ipopt_options may set
_NMPC_OPTIONS = ("tol", "max_iter", "max_cpu_time", "max_wall_time", "warm_start", "warm_start_dual", "print_level",
                 "options")


def check_sample_time(model: Any, dt: float, what: str = "EMPC") -> None:
    """Check that the controller's sample time is the model's (an RNN identified at 0.1 s predicts 0.1-s steps)."""
    mdt = getattr(model, "dt", None)
    if mdt is not None and abs(float(mdt) - float(dt)) > 1e-9 * max(1.0, abs(float(dt))):
        raise ConfigurationError(f"{what} dt = {dt} s differs from the model's sample time {mdt} s (its manifest's "
                                 "sample_time_s); use dt = the model's sample time or a model identified at dt")


#: ASSUMED cost per horizon stage of one EMPC step [s] on the reference machine (RTI/OSQP: 1.6 s for
#: N = 100000, i.e. ~16 us per stage; IPOPT about 10x; SQP up to sqp_max_iter QPs)
_STAGE_COST_S = {"lti": 16e-6, "rti": 16e-6, "sqp": 16e-6, "ipopt": 160e-6}


def warn_horizon_budget(cfg: EMPCConfig, budget_fraction: float = 0.5) -> float:
    """Estimate the EMPC step time from the horizon; return the estimate [s].

    Warns (``RuntimeWarning``) when it exceeds ``budget_fraction`` of the sample time.
    """
    import warnings

    per = _STAGE_COST_S.get(cfg.variant, 16e-6) * (cfg.sqp_max_iter if cfg.variant == "sqp" else 1)
    est = per * cfg.N
    if est > budget_fraction * cfg.dt:
        msg = (f"EMPC horizon N = {cfg.N} ({cfg.variant}): estimated {1e3 * est:.3g} ms per step, above "
               f"{100 * budget_fraction:g} % of the {1e3 * cfg.dt:g}-ms sample time; the loop will not run in real "
               "time (a shorter horizon or a coarser time grid)")
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    return est


def _check_model(model: Any) -> None:
    for attr in ("nx", "nu", "nd", "jacobians", "to_casadi"):
        if not hasattr(model, attr):
            raise ConfigurationError(f"EMPC model must implement the DiscreteModel protocol; missing {attr!r}")
    if (model.nx, model.nu, model.nd) != (2, 3, 1):
        raise DimensionError(f"EMPC model must have x = [NOx, soot], u = [p_im, chi_egr, w_inj], d = [N_e]; got "
                             f"nx={model.nx}, nu={model.nu}, nd={model.nd}")
    ctrl = getattr(model, "controls", None)
    if ctrl is not None and tuple(ctrl) != EMPC_INPUTS:
        raise ConfigurationError(f"EMPC model controls must be {list(EMPC_INPUTS)} in this order, got {list(ctrl)}; "
                                 "use RNN.with_inputs(['p_im_kpa', 'chi_egr', 'w_inj_mg'], ['speed_rpm'])")


def prediction_model(model: Any, config: EMPCConfig | None = None) -> Any:
    """Return the EMPC's prediction model: the RNN, or with ``airpath_lag_s`` the RNN behind the airpath lags."""
    cfg = config or EMPCConfig()
    _check_model(model)
    if cfg.airpath_lag_s is None:
        return model
    from ..models import InputLagModel

    tp, tc = cfg.airpath_lag_s
    return InputLagModel(model, {0: tp, 1: tc}, dt=cfg.dt)


def build_empc_ocp(model: Any, config: EMPCConfig | None = None) -> OCP:
    r"""Build the EMPC as one :class:`~lmpc.ocp.OCP` (formulation in the module docstring).

    ``model`` is the RNN; with ``config.airpath_lag_s`` the OCP's model is :func:`prediction_model` (state
    ``[NOx, soot, p_im, chi_egr]``), and the cost and the soot limit read its first two states.

    Terms (names): ``p_im_tracking`` :math:`\alpha(p^{trg}-p^{adj})^2`, ``chi_tracking``
    :math:`\beta(\chi^{trg}-\chi^{adj})^2`, ``fuel`` :math:`\gamma|w^{trg}-w^{adj}|`, ``nox``
    :math:`\eta|\mathrm{NOx}|`, ``soot`` (soft, :math:`\zeta\varepsilon`; only with a limit), the rate
    penalty ``R`` and the input bounds.  Parameters (``Param``): ``p_trg``, ``chi_trg``, ``w_trg`` (N,),
    ``u_lo``, ``u_hi`` (N, 3), ``soot_lim`` (scalar); reserved ``x0``, ``u_prev``, ``d`` (and ``x_prev``,
    ``d_prev`` in the velocity form).
    """
    cfg = config or EMPCConfig()
    model = prediction_model(model, cfg)
    pad = [0.0] * (model.nx - 2)
    ocp = OCP(model, N=cfg.N, dt=cfg.dt, form=cfg.form, name="empc")
    ocp.add_tracking("u", cfg.alpha, reference=Param("p_trg"), index=0, name="p_im_tracking")
    ocp.add_tracking("u", cfg.beta, reference=Param("chi_trg"), index=1, name="chi_tracking")
    ocp.add_l1(Affine(u=[[0.0, 0.0, -1.0]], const=Param("w_trg")), cfg.gamma, name="fuel")
    ocp.add_l1(Affine(x=[[1.0, 0.0, *pad]]), cfg.eta, name="nox")
    if cfg.soot_limit is not None:
        ocp.add_soft_bound(Affine(x=[[0.0, 1.0, *pad]]), upper=Param("soot_lim"), linear=cfg.zeta, name="soot")
    ocp.set_rate_penalty(np.asarray(cfg.R, dtype=float))
    ocp.set_input_bounds(Param("u_lo"), Param("u_hi"))
    if cfg.du_max is not None:
        d = np.asarray(cfg.du_max, dtype=float)
        ocp.set_rate_bounds(-d, d)
    return ocp


def paper_cost(X: np.ndarray, U: np.ndarray, u_prev: np.ndarray, p_trg: np.ndarray, chi_trg: np.ndarray,
               w_trg: np.ndarray, cfg: EMPCConfig) -> float:
    r"""Return the paper's cost written out by hand, for checks: a trajectory ``X`` (N+1, nx; NOx, soot first), ``U`` (N, 3).

    .. math::

        J = \sum_{j=0}^{N-1}\big[\alpha(p^{trg}_j - p_j)^2 + \beta(\chi^{trg}_j-\chi_j)^2
            + \gamma|w^{trg}_j - w_j| + \Delta u_j^\top R\Delta u_j\big]
            + \sum_{j=1}^{N}\big[\eta|\mathrm{NOx}_j| + \zeta\max(0, \mathrm{Soot}_j - \mathrm{Soot}^{lim})\big]

    (the slack term only with a limit; the minimal slack is :math:`\max(0, \mathrm{Soot}-\mathrm{Soot}^{lim})`).
    """
    X, U = np.asarray(X, float), np.asarray(U, float)
    dU = np.diff(np.vstack([np.asarray(u_prev, float), U]), axis=0)
    J = 0.0
    for j in range(U.shape[0]):
        J += cfg.alpha * (p_trg[j] - U[j, 0]) ** 2 + cfg.beta * (chi_trg[j] - U[j, 1]) ** 2
        J += cfg.gamma * abs(w_trg[j] - U[j, 2])
        J += float(dU[j] @ np.diag(cfg.R) @ dU[j])
    for j in range(1, X.shape[0]):
        J += cfg.eta * abs(X[j, 0])
        if cfg.soot_limit is not None:
            J += cfg.zeta * max(0.0, X[j, 1] - cfg.soot_limit)
    return float(J)


def _get(m: Mapping[str, Any], names: Sequence[str], what: str, default: Any = None) -> Any:
    for n in names:
        if n in m:
            return m[n]
    if default is not None:
        return default
    raise ConfigurationError(f"EMPC {what}: missing one of {list(names)}; got keys {sorted(m)}")


_NOX_KEYS = ("nox_ppm", "nox")
_SOOT_KEYS = ("soot_pct", "soot")
_NE_KEYS = ("N_e", "n_e", "speed_rpm", "n_e_rpm")
_WTRG_KEYS = ("w_inj_trg", "w_trg", "w_inj_trg_mg")


class EconomicMPC:
    r"""The EMPC supervisor (paper §III) as an lmpc :class:`~lmpc.control.base.Controller`.

    Every ``dt`` it returns ``u = [p_im_adj [kPa], chi_egr_adj [-], w_inj_adj [mg/stroke]]`` for the airpath
    MPC (set-points) and the fuel path.  Formulation and variants in the module docstring.

    Parameters
    ----------
    model : DiscreteModel
        The RNN (``lmpc.nn.RNN``) with controls ``[p_im_kpa, chi_egr, w_inj_mg]`` and disturbance
        ``[speed_rpm]``.
    maps : object with ``setpoints(n_e, w_inj) -> (p_im_trg_kpa, chi_trg)``
        The calibration maps (``lmpc.engine.calibration.default_maps()``); used when the references do not
        carry the targets.
    config : EMPCConfig, optional
    **overrides
        Fields of :class:`EMPCConfig` (``variant="sqp"``, ``solver="clarabel"``, ...).

    Measurement keys
    ----------------
    ``nox_ppm``, ``soot_pct`` (the RNN state, measured or estimated as in the paper), ``N_e`` (or ``n_e``,
    ``speed_rpm``) [rpm], ``w_inj_trg`` [mg/stroke] (the fuel target of the operating condition); with the
    airpath lags (``airpath_lag_s``) also ``p_im_kpa`` [kPa] and ``chi_egr`` [-], the lag states' start
    (without them: the previous plan's prediction).

    Reference keys (all optional)
    -----------------------------
    ``p_im_trg``, ``chi_trg`` (scalars or (N,) arrays; default: the maps at the current / previewed point),
    ``preview``: an object or mapping with ``n_e`` and ``w_inj_trg`` arrays of the next samples (used with
    ``preview=True``).

    Notes
    -----
    :meth:`step` never raises on numerics (unless ``fallback="raise"``) and always returns a finite ``u``:
    a failed solve applies the fallback (``shift`` the previous plan / ``hold`` the last input); a failure at
    the first step, with no plan yet, holds the map targets.

    Attributes
    ----------
    controller : LinearizedMPC or NMPC
        The generic controller that solves the OCP (``lti``/``rti``/``sqp``: :class:`lmpc.mpc.LinearizedMPC`
        with ``cold_start="hold"``; ``ipopt``: :class:`lmpc.nmpc.NMPC`).
    ocp : OCP
        The paper's OCP (:func:`build_empc_ocp`); ``model`` its prediction model, ``rnn`` the RNN.
    """

    def __init__(self, model: Any, maps: Any = None, config: EMPCConfig | None = None, **overrides: Any) -> None:
        cfg = config or EMPCConfig()
        if overrides:
            cfg = cfg.replace(**overrides)
        self.config = cfg
        check_sample_time(model, cfg.dt)
        warn_horizon_budget(cfg)
        if maps is None:
            from ..engine.calibration import default_maps

            maps = default_maps()
        self.maps = maps
        self.ocp = build_empc_ocp(model, cfg)
        self.rnn = model
        self.model = self.ocp.model                  # the prediction model (the RNN, or behind the airpath lags)
        self._nx = self.model.nx
        self.N = cfg.N
        self.variant = cfg.variant
        self.fallback = cfg.fallback
        self.controller: Any
        if cfg.variant == "ipopt":
            from ..nmpc import NMPC

            nopts: dict[str, Any] = {"tol": 1e-6, "max_iter": 200}
            nopts.update(cfg.ipopt_options)
            self.controller = NMPC(self.ocp, fallback=cfg.fallback, accept_inaccurate=cfg.accept_inaccurate, **nopts)
        else:
            # the first step (no plan) is linearized along the measured state held over the horizon
            self.controller = LinearizedMPC(self.ocp, variant=cfg.variant, solver=cfg.solver,
                                            solver_options={"max_iter": EMPC_MAX_ITER, **cfg.solver_options},
                                            fallback=cfg.fallback,
                                            sqp_max_iter=cfg.sqp_max_iter, sqp_tol=cfg.sqp_tol,
                                            accept_inaccurate=cfg.accept_inaccurate, cold_start="hold")
        N = self.N
        # the OCP's references, written in place every step (arrays handed to the controller as they are)
        self._refs: dict[str, Any] = {
            "d": np.zeros((N, 1)), "p_trg": np.zeros(N), "chi_trg": np.zeros(N), "w_trg": np.zeros(N),
            "u_lo": np.zeros((N, 3)), "u_hi": np.zeros((N, 3)),
        }
        if cfg.soot_limit is not None:
            self._refs["soot_lim"] = float(cfg.soot_limit)
        self._lo_band = np.array([cfg.p_im_band_kpa[0], cfg.chi_band[0]])
        self._hi_band = np.array([cfg.p_im_band_kpa[1], cfg.chi_band[1]])
        self._rng_lo = np.array([cfg.p_im_range_kpa[0], cfg.chi_range[0]])
        self._rng_hi = np.array([cfg.p_im_range_kpa[1], cfg.chi_range[1]])
        # the same as Python floats for the scalar hot path (held targets)
        self._held = (float(cfg.p_im_range_kpa[0]), float(cfg.chi_range[0]), float(cfg.p_im_range_kpa[1]),
                      float(cfg.chi_range[1]), float(cfg.p_im_band_kpa[0]), float(cfg.chi_band[0]),
                      float(cfg.p_im_band_kpa[1]), float(cfg.chi_band[1]), float(cfg.p_im_floor_kpa),
                      float(cfg.fuel_min_fraction))
        self._reach = None
        if cfg.reachable_set:
            from ..engine.reachable import load_reachable_set

            self._reach = load_reachable_set()
        self.reset()

    # ------------------------------------------------------------------ state
    @property
    def qp_layout(self):
        """The :class:`~lmpc.qp.layout.QPLayout` of the sparse QP (``None`` for the ``ipopt`` variant)."""
        return None if self.variant == "ipopt" else self.controller.qp_layout()

    @property
    def plan(self) -> dict[str, np.ndarray] | None:
        """The controller's last usable plan ``{"x": (N+1, nx), "u": (N, 3)}`` (``None`` before one)."""
        return self.controller.plan

    @property
    def ocp_params(self) -> dict[str, Any] | None:
        """The OCP parameter values of the last step (``x0``, ``u_prev``, ``d``, targets, bounds, ``soot_lim``).

        The arrays are the EMPC's own, rewritten at the next step: copy them to keep them.
        """
        return self.controller.last_params

    def wrap_solver(self, wrap: Callable[[Any], Any]) -> None:
        """Replace the QP backend by ``wrap(backend)`` (:meth:`lmpc.mpc.LinearizedMPC.wrap_solver`).

        E.g. a recorder of the QPs or a condensing adapter.  Raises :class:`~lmpc.errors.ConfigurationError`
        for the ``ipopt`` variant, which has no QP backend.
        """
        if self.variant == "ipopt":
            raise ConfigurationError(f"the {self.variant!r} variant has no QP backend to wrap")
        self.controller.wrap_solver(wrap)

    def reset(self, measurement: Mapping[str, Any] | None = None,
              references: Mapping[str, Any] | None = None) -> None:
        """Forget the plan; with a measurement, start from the map targets at the current point."""
        self.controller.reset()
        self._has_u_prev = False
        self._u_applied: np.ndarray | None = None
        if measurement is not None:
            self._set_targets(measurement, references or {})
            self._start_input()

    def _start_input(self) -> None:
        r = self._refs
        self.set_applied_input(np.array([r["p_trg"][0], r["chi_trg"][0], r["w_trg"][0]]))

    def set_applied_input(self, u: Any) -> None:
        """Take ``u`` (p_im [kPa], chi_egr [-], w_inj [mg/stroke]) as the input applied before the next step."""
        self.controller.set_applied_input(u)
        self._has_u_prev = True
        self._u_applied = np.array(u, dtype=float)

    def force_failure(self, n: int = 1) -> None:
        """Make the next ``n`` solves report a numerical error (tests of the fallback path)."""
        self.controller.force_failure(n)

    # ------------------------------------------------------------------ parameters
    def _set_targets(self, meas: Mapping[str, Any], refs: Mapping[str, Any]) -> None:
        cfg, N, p = self.config, self.N, self._refs
        ne = float(_get(meas, _NE_KEYS, "measurement (engine speed)"))
        wt = float(_get(meas, _WTRG_KEYS, "measurement (fuel target)"))
        prev = refs.get("preview") if cfg.preview else None
        if prev is not None:
            ne_h = np.asarray(prev["n_e"] if isinstance(prev, Mapping) else prev.n_e, dtype=float)[:N]
            wt_h = np.asarray(prev["w_inj_trg"] if isinstance(prev, Mapping) else prev.w_inj_trg, dtype=float)[:N]
            if ne_h.size < N:
                ne_h = np.concatenate([ne_h, np.full(N - ne_h.size, ne_h[-1] if ne_h.size else ne)])
                wt_h = np.concatenate([wt_h, np.full(N - wt_h.size, wt_h[-1] if wt_h.size else wt)])
            ne_h[0], wt_h[0] = ne, wt
            p["d"][:, 0] = ne_h
            p["w_trg"][:] = wt_h
            if "p_im_trg" in refs and np.ndim(refs["p_im_trg"]) == 1:
                pt, ct = np.asarray(refs["p_im_trg"], float)[:N], np.asarray(refs["chi_trg"], float)[:N]
            else:
                pt, ct = self.maps.setpoints(ne_h, wt_h)
            p["p_trg"][:] = pt
            p["chi_trg"][:] = ct
        else:
            p["d"].fill(ne)
            p["w_trg"].fill(wt)
            if "p_im_trg" in refs and "chi_trg" in refs:
                pt, ct = refs["p_im_trg"], refs["chi_trg"]
            else:
                pt, ct = self.maps.setpoints(ne, wt)
            if np.ndim(pt) == 0 and np.ndim(ct) == 0:
                # hot path (held targets, the default): every stage has the same bounds -- scalar arithmetic
                self._fill_held_bounds(float(pt), float(ct), wt)
                return
            p["p_trg"][:] = pt
            p["chi_trg"][:] = ct
        # input bounds: bands around the targets, inside the reachable ranges; fuel in [0.9 w_trg, w_trg]
        lo, hi = p["u_lo"], p["u_hi"]
        lo[:, 0] = p["p_trg"] - self._lo_band[0]
        lo[:, 1] = p["chi_trg"] - self._lo_band[1]
        hi[:, 0] = p["p_trg"] + self._hi_band[0]
        hi[:, 1] = p["chi_trg"] + self._hi_band[1]
        np.maximum(lo[:, :2], self._rng_lo, out=lo[:, :2])
        np.maximum(lo[:, 0], np.minimum(p["p_trg"], cfg.p_im_floor_kpa), out=lo[:, 0])
        np.minimum(hi[:, :2], self._rng_hi, out=hi[:, :2])
        np.minimum(lo[:, :2], hi[:, :2], out=lo[:, :2])      # a target outside the range: pin to the edge
        w = np.maximum(p["w_trg"], 0.0)
        lo[:, 2] = cfg.fuel_min_fraction * w
        hi[:, 2] = w

    def _fill_held_bounds(self, pt: float, ct: float, wt: float) -> None:
        """Write the targets and input bounds of a horizon with held targets (the same for every stage)."""
        p = self._refs
        p["p_trg"].fill(pt)
        p["chi_trg"].fill(ct)
        rl0, rl1, rh0, rh1, bl0, bl1, bh0, bh1, floor, fmin = self._held
        plo, phi = max(rl0, pt - bl0, min(pt, floor)), min(rh0, pt + bh0)
        clo, chi = max(rl1, ct - bl1), min(rh1, ct + bh1)
        w = max(wt, 0.0)
        p["u_lo"][:] = (min(plo, phi), min(clo, chi), fmin * w)
        p["u_hi"][:] = (phi, chi, w)

    # ------------------------------------------------------------------ the step
    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None) -> ControlStep:
        """Run one EMPC sample (see the class docstring); return the adjusted set-points and fuel."""
        t0 = time.perf_counter()
        refs = references or {}
        p = self._refs
        nox = float(measurement["nox_ppm"]) if "nox_ppm" in measurement else \
            float(_get(measurement, _NOX_KEYS, "measurement (NOx)"))
        soot = float(measurement["soot_pct"]) if "soot_pct" in measurement else \
            float(_get(measurement, _SOOT_KEYS, "measurement (soot)"))
        self._set_targets(measurement, refs)
        if not self._has_u_prev:
            self._start_input()
        x0 = np.array([nox, soot]) if self._nx == 2 else np.array([nox, soot, *self._airpath_state(measurement)])
        t1 = time.perf_counter()
        # the state vector is the measurement; N_e over the horizon is the references' "d" (N, 1)
        st = self.controller.step(x0, p)          # LinearizedMPC (lti/rti/sqp) or NMPC (ipopt)
        u = st.u
        proj = False
        if self._reach is not None:
            pr, cr = self._reach.project(float(p["d"][0, 0]), float(p["w_trg"][0]), float(u[0]), float(u[1]))
            if pr != u[0] or cr != u[1]:
                proj = abs(pr - u[0]) > 1e-9 or abs(cr - u[1]) > 1e-12
                u = u.copy()
                u[0], u[1] = pr, cr
                self.controller.set_applied_input(u)
        self._u_applied = u
        timings = st.timings
        timings["prepare"] += t1 - t0
        pt0 = float(p["p_trg"][0])
        info = {"p_im_trg": pt0, "p_im_trg_kpa": pt0, "chi_trg": float(p["chi_trg"][0]),
                "w_inj_trg": float(p["w_trg"][0]), "reachable_projected": proj}
        info.update(st.info)
        if "exception" in info:                    # the EMPC's name for a solver exception's record
            info["error"] = info.pop("exception")
        plan = st.plan
        if plan and self.config.soot_limit is not None:
            plan["soot_slack"] = np.asarray(self.controller.solution.slacks["soot"]).reshape(-1)
        timings["total"] = time.perf_counter() - t0
        st.u, st.status, st.info = u, str(st.status), info        # the controller's step, completed
        return st

    def _airpath_state(self, meas: Mapping[str, Any]) -> tuple[float, float]:
        """Return the lag states: the measured ``p_im_kpa``, ``chi_egr``.

        Without them (e.g. the RNN-surrogate loop) the previous plan's prediction, else the last set-points.
        """
        if "p_im_kpa" in meas and "chi_egr" in meas:
            return float(meas["p_im_kpa"]), float(meas["chi_egr"])
        plan = self.controller.plan
        if plan is not None:
            return float(plan["x"][1, 2]), float(plan["x"][1, 3])
        u = self._u_applied
        if u is None:
            raise ConfigurationError("EconomicMPC: no applied input yet (reset with a measurement, or "
                                     "set_applied_input) before step()")
        return float(u[0]), float(u[1])

    def nonlinear_cost(self, U: np.ndarray) -> tuple[float, np.ndarray]:
        """Return the exact OCP cost of the input sequence ``U`` (N, 3) and its rollout ``X`` (N+1, nx).

        Rolled out through the prediction model from the last step's measured state, with the last step's
        parameters (minimal slacks).
        """
        params = self.controller.last_params
        if params is None:
            raise ConfigurationError("nonlinear_cost needs a step first (the measured state and the targets)")
        U = np.asarray(U, dtype=float).reshape(self.N, 3)
        X = self.controller.rollout(U, params)
        return self.ocp.evaluate(X, U, params)["cost"], X

    def __repr__(self) -> str:
        c = self.config
        return (f"EconomicMPC(variant={c.variant!r}, solver={c.solver!r}, N={c.N}, eta={c.eta}, "
                f"soot_limit={c.soot_limit})")
