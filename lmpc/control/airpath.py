r"""Airpath MPC: a feed-forward MPC plus a feedback rate-based MPC, as QPs (RTI) or with IPOPT.

The paper's airpath controller (Zhang et al. ACC 2024 §III, after Liao 2020 / Zhang 2022) moves the EGR
valve and the VGT so that the intake pressure and the EGR rate follow their set-points.  With the
discrete airpath model :math:`x_{k+1} = F(x_k, u_k, d_k)`, :math:`y_k = h(x_k)` of
:mod:`lmpc.control.airpath_model` (:math:`u = [u_{egr}, u_{vgt}]`, :math:`d = [N_e, w_{inj}]`,
:math:`y = [p_{im}\,[\mathrm{kPa}], \chi_{egr}]`), every 20 ms it solves two OCPs:

**Feed-forward MPC** (positional form) on the controller's *internal model copy* :math:`\hat x^{ff}`,
driven by the feed-forward commands only (not by the measurement):

.. math::

    \min_{u}\ \sum_{k=1}^{N} \|y_k - r_k\|^2_{Q} + \sum_{k=0}^{N-1} \|u_k - u_{k-1}\|^2_{R_{ff}}
    \quad\text{s.t.}\quad x_0 = \hat x^{ff},\ x_{k+1} = F(x_k, u_k, d_k),\
    \underline u \le u_k \le \overline u,\ |u_k - u_{k-1}| \le \rho\,\overline{\Delta u},

with :math:`u_{-1}` the previous feed-forward command.  The first move :math:`u^{ff}_0` advances the
internal model, :math:`\hat x^{ff} \leftarrow F(\hat x^{ff}, u^{ff}_0, d_0)`.

**Feedback rate-based MPC** (velocity form, :mod:`lmpc.ocp`) on the measured state :math:`x_k` and
the previous one :math:`x_{k-1}`, with the correction :math:`u^{fb}` as input and the feed-forward plan
as a previewed disturbance (model ``feedback=True``: :math:`x_{k+1} = F(x_k, u^{fb}_k + u^{ff}_k, d_k)`):

.. math::

    \min_{u^{fb}}\ \sum_{k=1}^{N} \|y_k - r_k\|^2_{Q} + \sum_{k=0}^{N-1} \|\Delta u^{fb}_k\|^2_{R_{fb}}
    \quad\text{s.t.}\quad x_{k+1} - x_k = F(x_k,\cdot) - F(x_{k-1},\cdot)\ \text{(velocity form)},

    \underline u - u^{ff}_k \le u^{fb}_k \le \overline u - u^{ff}_k,\qquad
    -\overline{\Delta u} - \Delta u^{ff}_k \le \Delta u^{fb}_k \le \overline{\Delta u} - \Delta u^{ff}_k,

so that the applied command :math:`u_k = u^{ff}_k + u^{fb}_k` satisfies the actuator bounds and rate
limits.  The velocity form carries the measured one-step model error as a constant bias through the
prediction, which makes the tracking offset-free (the correction integrates :math:`\Delta u^{fb}`).

**One MPC on the measured state** (``structure="state_feedback"``, :meth:`AirpathMPC.fast_tracking`, the closed
loops' default through :func:`make_airpath`): the feed-forward OCP alone, started from the measured state every
step, over a 1-s non-uniform grid, with a soft band on chi and a 1-norm on the p_im error; its first move is
applied (docs/airpath.md, "One MPC on the measured state").

**Solution: a composition of two controllers.**  ``variant="qp"``: each OCP is solved by its own
:class:`lmpc.LinearizedMPC` (``ff_mpc``, ``fb_mpc``; real-time iteration, one QP per sub-problem per step,
the model linearized with exact AD Jacobians along the previous plan shifted by one step, transcribed
sparsely or condensed and solved by any backend of :func:`lmpc.qp.backends.make_solver`, frozen Jacobians
between relinearizations).  The airpath's own linearizations enter through the controllers' ``linearizer``
hook: the feed-forward's non-uniform grid (:meth:`AirpathMPC._linearize_grid`) and the feedback's reuse of
the feed-forward Jacobians (:meth:`AirpathMPC._linearize_fb`).  ``variant="ipopt"``: two
:class:`lmpc.NMPC` on the same two OCPs (the nonlinear reference).  ``AirpathMPC`` itself computes the
steady-state target, the references of both OCPs, the internal model and the applied command
(docs/airpath.md, "The composition").

**State.**  The 8 engine states (pressures, O2 fractions, turbo speed, actuator positions) are taken as
measured from the plant; the delay states are the controller's own record of the commands it applied.

**Fallback.**  A sub-problem whose solve is not ``optimal``/``inaccurate`` or returns non-finite values
applies the declared policy (:mod:`lmpc.control.base`): ``shift`` the previous plan, ``hold`` the last
input, or ``raise``.  The applied command is then projected onto the bounds and rate limits, so it is
always finite and admissible; the event is recorded in the :class:`~lmpc.control.base.ControlStep`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError, SolverError
from ..linearize import LTVTrajectory, affine_term, grid_key, hold_stages, linearize, shift, shift_grid
from ..models import BufferedFunction
from .base import ControlStep, check_fallback

__all__ = ["AIRPATH_PRESETS", "AirpathMPC", "AirpathWeights", "FAST_TRACKING", "LONG_FF_STAGE_STEPS", "STABILIZED", "STRUCTURES",
           "VARIANTS", "default_airpath_preset", "default_solver_options", "make_airpath", "preset_weights", "rate_limit_default", "u_lower_default", "u_upper_default"]

VARIANTS = ("qp", "ipopt")
#: ``structure``: the paper's FF MPC on an internal model + FB rate-based MPC, or one MPC on the measured state
STRUCTURES = ("composition", "state_feedback")
#: actuator bounds used by the MPC: EGR 0-80 % (the valve area is flat above 80.06 %), VGT 20-100 %
u_lower_default = np.array([0.0, 20.0])
u_upper_default = np.array([80.0, 100.0])
#: the MPC's actuator rate limit [% per 20-ms sample]
rate_limit_default = np.array([10.0, 10.0])
_USABLE = ("optimal", "inaccurate")
#: the feed-forward MPC's long-horizon time grid: 20-ms steps per stage (11 stages, 50 steps = 1.0 s)
LONG_FF_STAGE_STEPS = (1, 1, 1, 2, 2, 3, 4, 6, 8, 10, 12)
_RESYNC_SCALE = np.array([3e3, 6e3, 1e-2, 1e-2, 0.0])
#: the opt-in options of :meth:`AirpathMPC.stabilized` (chosen on the airpath-steps grid, docs/airpath.md)
STABILIZED = {"ff_terminal_state": 10.0, "fb_terminal_state": 10.0, "setpoint_integral": 0.1}
#: the options of :meth:`AirpathMPC.fast_tracking` (with :meth:`AirpathWeights.fast_tracking`; docs/airpath.md)
FAST_TRACKING = {"structure": "state_feedback", "ff_stage_steps": "long", "chi_band": 0.004, "l1_pim": 1.0}
#: the linear and quadratic penalties of the chi band's excess (per unit of chi; ``chi_band``)
_BAND_PENALTY = (1e3, 1e6)
#: bounds of the set-point error integral (``setpoint_integral``) [kPa, -]
_INTEGRAL_LIMIT = np.array([10.0, 0.02])
#: the set-point error integrates only while it is within this band [kPa, -] (no wind-up during transients)
_INTEGRAL_BAND = np.array([5.0, 0.01])
#: the states of the terminal costs: the gas and turbo states (p_im, p_em, X_Oim, X_Oem, omega_t)
_TERMINAL_STATES = np.arange(5)
#: their weight per unit of ``ff_terminal_state`` / ``fb_terminal_state``: the re-sync scales of the gas states
#: (3 kPa, 6 kPa, 0.01, 0.01) and 300 rad/s for the turbo
_TERMINAL_Q = np.diag(np.r_[_RESYNC_SCALE[:4], 300.0] ** -2.0)
#: backends whose tolerance is a (relative) duality gap: they get tol "mid" by default
_INTERIOR_POINT = ("qpsolvers:piqp", "qpsolvers:ecos", "qpsolvers:highs",
                   "cvxpy")


def default_solver_options(solver: str) -> dict[str, Any]:
    r"""Return the airpath MPC's default options of a QP backend (:func:`lmpc.qp.backends.make_solver`).

    ``tol="low"`` and warm start for all; OSQP without polishing, checking termination every 2
    iterations (warm-started airpath QPs converge in 1-5 ADMM iterations of ~7 us each; checking every
    5 forced at least 5, and every check costs about one iteration).  Tolerance semantics differ between backends: OSQP stops on primal/dual residuals, but an
    interior-point solver stops when the duality gap is small *absolutely or relative to the objective*.
    The airpath QPs' objective omits the constant :math:`\sum_k \|r_k\|^2_Q` of the tracking terms and is
    about :math:`-10^4` at the optimum, so a relative gap of 1e-3 let Clarabel stop with the feedback
    moves ~1 % off (the 15x worse closed loop measured before).  Clarabel therefore gets
    ``tol_gap_rel = 1e-12`` (only the absolute gap counts, 8-9 iterations instead of 5); the other
    interior-point backends get ``tol="mid"``.
    """
    so: dict[str, Any] = {"tol": "low", "warm_start": True}
    if solver == "osqp":
        so.update({"polish": False, "check_termination": 2})
    elif solver == "clarabel":
        so["settings"] = {"tol_gap_rel": 1e-12}
    elif solver == "qpsolvers:clarabel":
        so["solver_options"] = {"tol_gap_rel": 1e-12}
    elif solver in _INTERIOR_POINT:
        so["tol"] = "mid"
    return so


class AirpathWeights:
    r"""Weights of both OCPs (physical units).

    Parameters
    ----------
    q_pim : weight per kPa^2 of intake-pressure error (default 1/5^2; 0.25 in :meth:`long_horizon`).
    q_chi : weight per unit^2 of EGR-rate error (default 1/0.02^2).
    r_ff, r_fb : weights per %^2 of EGR and VGT moves of the feed-forward and feedback MPC.  ``r_fb``
        (default 0.05) damps the feedback: with 5e-3 the *exact* solution of the feedback QP is unstable
        under the model error (a set-point step ran the EGR valve into its bound), which only the loose,
        warm-started OSQP solves had hidden.
    s_u : weights per %^2 of the feed-forward input's distance to the steady-state target (default 1e-2, which
        the 0.2-s horizon needs to converge to the right point; also in :meth:`long_horizon`, where 1e-3 settled
        chi slower in the weight study).
    terminal_ff, terminal_fb : factors on the output weight at the last step ``N`` of each OCP (a terminal
        cost :math:`(\text{factor}-1)\,\|y_N - r_N\|^2_Q` added to the stage cost; 1 = none).
    s_fb : weights per %^2 on the level of the feedback correction :math:`\|u^{fb}_k\|^2` (default 0 keeps the
        correction a pure integrator; 1e-3 in :meth:`long_horizon`, which keeps it from drifting along the
        EGR valve's flat direction: without it the 1-s-horizon controller kept a +9.7 % EGR correction and a
        -1.0 kPa offset 12 s after a step at 1200 rpm / 100 mg).
    """

    def __init__(self, q_pim: float = 1.0 / 25.0, q_chi: float = 1.0 / 4e-4,
                 r_ff: tuple[float, float] = (2e-3, 2e-3), r_fb: tuple[float, float] = (5e-2, 5e-2),
                 s_u: tuple[float, float] = (1e-2, 1e-2), terminal_ff: float = 1.0, terminal_fb: float = 1.0,
                 s_fb: tuple[float, float] = (0.0, 0.0)) -> None:
        self.q_pim, self.q_chi = float(q_pim), float(q_chi)
        self.terminal_ff, self.terminal_fb = float(terminal_ff), float(terminal_fb)
        for nm, v in (("terminal_ff", self.terminal_ff), ("terminal_fb", self.terminal_fb)):
            if not (np.isfinite(v) and v >= 1.0):
                raise ConfigurationError(f"AirpathWeights.{nm} must be finite and >= 1, got {v}")
        self.s_fb = np.asarray(s_fb, dtype=float).reshape(2)
        if not (np.all(np.isfinite(self.s_fb)) and np.all(self.s_fb >= 0)):
            raise ConfigurationError(f"AirpathWeights.s_fb must be finite and >= 0, got {self.s_fb.tolist()}")
        self.s_u = np.asarray(s_u, dtype=float).reshape(2)
        if not (np.all(np.isfinite(self.s_u)) and np.all(self.s_u >= 0)):
            raise ConfigurationError(f"AirpathWeights.s_u must be finite and >= 0, got {self.s_u.tolist()}")
        self.r_ff = np.asarray(r_ff, dtype=float).reshape(2)
        self.r_fb = np.asarray(r_fb, dtype=float).reshape(2)
        for nm, q in (("q_pim", self.q_pim), ("q_chi", self.q_chi)):
            if not (np.isfinite(q) and q >= 0):
                raise ConfigurationError(f"AirpathWeights.{nm} must be finite and >= 0, got {q}")
        for nm, r in (("r_ff", self.r_ff), ("r_fb", self.r_fb)):
            if not (np.all(np.isfinite(r)) and np.all(r > 0)):
                raise ConfigurationError(f"AirpathWeights.{nm} must be finite and > 0, got {r.tolist()}")

    @classmethod
    def previous(cls) -> AirpathWeights:
        """Return the weights of the 0.2-s uniform-horizon airpath MPC (the defaults), for comparisons."""
        return cls(q_pim=1.0 / 25.0, q_chi=1.0 / 4e-4, r_ff=(2e-3, 2e-3), r_fb=(5e-2, 5e-2), s_u=(1e-2, 1e-2),
                   s_fb=(0.0, 0.0))

    @classmethod
    def long_horizon(cls) -> AirpathWeights:
        """Return the weights of the 1-s feed-forward horizon (:meth:`AirpathMPC.long_horizon`).

        From the weight study of ``lmpc bench airpath-steps --study-only`` (docs/airpath.md).
        """
        return cls(q_pim=0.25, q_chi=1.0 / 4e-4, r_ff=(2e-3, 2e-3), r_fb=(5e-2, 5e-2), s_u=(1e-2, 1e-2),
                   s_fb=(1e-3, 1e-3))

    @classmethod
    def fast_tracking(cls) -> AirpathWeights:
        """Return the weights of :meth:`AirpathMPC.fast_tracking`: :meth:`long_horizon`'s with ``s_u = 1e-3``.

        With one MPC on the measured state the pull towards the steady-state actuators (``s_u``) only slows
        the transients: 1e-2 settled p_im at a median 0.40x the open-loop step against 0.35x with 1e-3
        (docs/airpath.md).  ``s_fb`` has no effect there (no feedback OCP).
        """
        w = cls.long_horizon()
        w.s_u = np.array([1e-3, 1e-3])
        return w

    def __repr__(self) -> str:
        return "AirpathWeights(" + ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items()) + ")"

    def to_dict(self) -> dict[str, Any]:
        """Return the weights as JSON-ready data (arrays as lists)."""
        return {"q_pim": self.q_pim, "q_chi": self.q_chi, "r_ff": self.r_ff.tolist(), "r_fb": self.r_fb.tolist(),
                "s_u": self.s_u.tolist(), "terminal_ff": self.terminal_ff, "terminal_fb": self.terminal_fb,
                "s_fb": self.s_fb.tolist()}


def _finite(a: np.ndarray) -> bool:
    """Return whether every entry of a float array is finite (a finite sum proves it; element-wise otherwise)."""
    t = float(np.add.reduce(a, axis=None))
    return (t - t == 0.0) or bool(np.isfinite(a).all())


_SCALARS = (float, int, np.floating, np.integer)


def _fill_horizon(out: np.ndarray, v: Any, N: int, name: str) -> None:
    """Write :func:`_horizon` of ``v`` into ``out`` (a view of length N+1); scalars take a fast path."""
    if isinstance(v, _SCALARS) and not isinstance(v, bool):
        f = float(v)
        if f - f != 0.0:
            raise ConfigurationError(f"references[{name!r}] must be finite, got {[f]}")
        out[...] = f
    else:
        out[...] = _horizon(v, N, name)


def _horizon(v: Any, N: int, name: str) -> np.ndarray:
    """Return a scalar or a preview (length >= 1) as an (N+1,) array, the last value held."""
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.size == 0:
        raise DimensionError(f"references[{name!r}] is empty")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"references[{name!r}] must be finite, got {a[:5].tolist()}")
    out = np.empty(N + 1)
    n = min(a.size, N + 1)
    out[:n] = a[:n]
    out[n:] = a[n - 1]
    return out


class AirpathMPC:
    r"""The paper's airpath controller: feed-forward MPC + feedback rate-based MPC (module docstring).

    Implements the :class:`~lmpc.control.base.Controller` protocol.  ``ff_mpc`` and ``fb_mpc`` are the two
    sub-controllers (:class:`lmpc.LinearizedMPC`, or :class:`lmpc.NMPC` with ``variant="ipopt"``).

    Parameters
    ----------
    N : int
        Horizon (moves) of the feedback OCP (default 10, i.e. 0.2 s) and of the feed-forward OCP when
        ``ff_stage_steps`` is None.
    ff_stage_steps : sequence of ints, None or "long"
        The feed-forward OCP's time grid in 20-ms steps per stage (:class:`lmpc.ocp.OCP` ``stage_steps``);
        None (default) = ``N`` stages of one step (0.2 s); ``"long"`` = :data:`LONG_FF_STAGE_STEPS`
        (11 stages, 1.0 s, the first three one step long; see :meth:`long_horizon`).  The FF stages are linearized by
        :meth:`_linearize_grid`; the feedback OCP stays on the 20-ms grid and receives the FF plan
        resampled on it.
    ff_time_weighting : bool
        Weight the FF output tracking at the end of stage ``k`` by its length ``m_k`` (a quadrature of
        the continuous-time cost; default True).
    dt : float
        Sample time [s] (default 0.02).
    variant : {"qp", "ipopt"}
        RTI with one QP per sub-problem per step, or the IPOPT reference on the same OCPs.
    solver : str
        QP backend name (:func:`lmpc.qp.backends.make_solver`), e.g. ``"osqp"``, ``"clarabel"``,
        ``"qpsolvers:daqp"``.
    condensed : bool
        Solve the condensed (dense, states eliminated) QP instead of the sparse one.
    solver_options : dict, optional
        Options of the backend (default ``tol="low"``, ``warm_start=True``; for OSQP also ``polish``
        off and ``check_termination=2`` where the backend accepts them).
    ipopt_options : dict, optional
        Options of :class:`lmpc.nmpc.NMPC` (default ``tol=1e-4``, ``max_iter=200``, warm start).
    delays : {"states", "none"}
        Transport delays as delay states in the prediction model, or left out.
    n_sub, n_fixed_point : int
        RK4 sub-steps and cylinder-temperature fixed-point iterations of the prediction model (defaults
        1 and 4; 4 and 8 reproduce the plant exactly).  With 2 fixed-point iterations the model's
        steady-state gain in the weak EGR direction near 72 % EGR has the wrong sign, and a solver that
        solves the feedback QP exactly integrates the correction away (a slow drift that OSQP's loose
        tolerance happened to hide).
    weights : AirpathWeights, optional
    u_lower, u_upper : (2,) actuator bounds [%] (default EGR 0-80, VGT 20-100).
    rate_limit : (2,) rate limits [% per sample] (default 10 %/20 ms = 500 %/s for both).
    ff_rate_share : float
        Share of the rate limit the feed-forward MPC may use (the rest stays for the feedback).
    fb_linearization : {"own", "shared"}
        Linearize the feedback model along its own shifted plan (its Jacobians refreshed when the
        feed-forward's are), or reuse the feed-forward Jacobians (one Jacobian evaluation per step instead
        of two).
    fb_reference : {"ff_prediction", "mixed", "setpoint"}
        What the feedback MPC tracks: the outputs the feed-forward MPC predicts for its plan (default; the
        feedback then acts on the model error only, and at steady state that prediction is the set-point),
        ``"mixed"``: p_im from the FF prediction (the EGR -> p_im response is non-minimum-phase over the
        feedback's 0.2 s) and chi_egr from its set-point (chi settles faster, p_im slower: weight study in
        docs/airpath.md), or the set-points themselves.
    fallback : {"shift", "hold", "raise"}
    params : EngineParams, optional
        Engine parameters of the prediction model (default: the plant's).
    jit : bool
        Compile the model functions to C (cached).
    relinearize_every : int
        Multi-rate linearization (default 10 = every 0.2 s): the exact Jacobians ``A, B, E, Cx, Cu, Cd``
        are evaluated every that many steps, and also whenever the shifted feed-forward plan's inputs
        moved more than ``relinearize_tol`` [%] (default 0.5) at any stage from those of the last
        relinearization (so transients relinearize every step); in between only the values ``F``, ``Y``
        of the nonlinear model along the shifted plan are, and the Jacobians of the last relinearization
        are kept.  The
        QP matrices ``P``, ``A`` of both sub-problems are then unchanged, so OSQP skips its KKT
        refactorization (only ``q``, ``l``, ``u`` are sent).  ``1`` (or ``relinearize_tol=0``) is the
        classical RTI (Jacobians every step).
    ff_terminal_state : float
        Opt-in (default 0 = off): weight of a terminal cost on the FF's gas/turbo states (p_im, p_em, X_Oim,
        X_Oem, omega_t, scaled by 3 kPa, 6 kPa, 0.01, 0.01, 300 rad/s) at the end of its horizon, towards the
        steady-state target's states: the 0.2-s FF then steers the turbo's slow mode towards the target's.
    fb_terminal_state : float
        Opt-in (default 0): the same terminal cost on the feedback OCP, towards the FF's predicted state at the
        end of the feedback horizon.  It stops the default's divergence (the 0.2-s velocity-form feedback
        integrating its correction along the turbo's slow mode; docs/airpath.md).
    setpoint_integral : float
        Opt-in (default 0) integral gain [1/s] of the set-point error :math:`r - y(x)` at the measured state;
        the integral shifts the set-points of the steady-state target, the FF and (through its prediction)
        the FB.  Integrates only while the error is within 5 kPa / 0.01 (conditional integration) and the last
        target was reachable (anti-windup); bounded by 10 kPa / 0.02; reset by :meth:`reset`.
    structure : {"composition", "state_feedback"}
        ``"composition"`` (default): the paper's FF MPC on the internal model plus the FB rate-based MPC.
        ``"state_feedback"``: the FF OCP alone, started every step from the *measured* state (no internal
        model, no re-sync, no feedback OCP: one QP per step); the applied command is its first move.
        With the 1-s grid this is :meth:`fast_tracking` (docs/airpath.md, "One MPC on the measured state").
    chi_band : float
        Opt-in (default 0 = off): a soft band :math:`|\chi_{egr} - \chi_{ref}| \le` ``chi_band`` on the FF's
        predicted EGR rate at every stage, its excess penalized by :math:`10^3 \varepsilon + 10^6 \varepsilon^2`
        (a slack, :meth:`lmpc.ocp.OCP.add_soft_bound`).  Within the band chi costs only its tracking weight, so
        the VGT may move p_im while chi stays in the band instead of being held at its set-point.
    l1_pim : float
        Opt-in (default 0): weight per kPa of a 1-norm on the FF's p_im error at every stage (an LP epigraph,
        times the stage length with ``ff_time_weighting``): a push towards the set-point that does not fade
        as the error gets small, as the quadratic one does.
    refine_tol : {"low", "mid", "high"}, float or None
        Opt-in (default None): accuracy on demand for the FF QP (:class:`lmpc.LinearizedMPC` ``refine_tol``).
        When a soft-bound slack of its solution (the chi band's) exceeds ``refine_slack``, the QP is solved
        again from the backend's last iterate at this tolerance.  At OSQP's loose default tolerance a
        solution can trade the stiff band penalty for p_im: on a WHTC tip-in it closed the EGR valve with chi
        far below its set-point, where the exact solution (Clarabel, or OSQP at 1e-6) holds chi in its band.
    refine_slack : float
        The chi-band excess above which the FF QP is refined (default 1e-3).
    """

    def __init__(self, *, N: int = 10, dt: float = 0.02, variant: str = "qp", solver: str = "osqp",
                 condensed: bool = False, solver_options: Mapping[str, Any] | None = None,
                 ipopt_options: Mapping[str, Any] | None = None, delays: str = "states", n_sub: int = 1,
                 n_fixed_point: int | None = 4, weights: AirpathWeights | None = None,
                 u_lower: Any = None, u_upper: Any = None, rate_limit: Any = None,
                 ff_rate_share: float = 1.0, fb_linearization: str = "shared", fb_reference: str = "ff_prediction",
                 fallback: str = "shift",
                 params: Any = None, jit: bool = True, relinearize_every: int = 10,
                 relinearize_tol: float = 0.5, resync_tol: float | None = 1.0,
                 ff_stage_steps: Any = None, ff_time_weighting: bool = True, ff_terminal_state: float = 0.0,
                 fb_terminal_state: float = 0.0, setpoint_integral: float = 0.0,
                 structure: str = "composition", chi_band: float = 0.0, l1_pim: float = 0.0,
                 refine_tol: str | float | None = None, refine_slack: float = 1e-3) -> None:
        from .airpath_model import build_airpath_model

        if variant not in VARIANTS:
            raise ConfigurationError(f"variant must be one of {VARIANTS}, got {variant!r}")
        if fb_linearization not in ("own", "shared"):
            raise ConfigurationError(f"fb_linearization must be 'own' or 'shared', got {fb_linearization!r}")
        if not (isinstance(N, int) and N >= 1):
            raise ConfigurationError(f"N must be an integer >= 1, got {N!r}")
        if not (0.0 < float(ff_rate_share) <= 1.0):
            raise ConfigurationError(f"ff_rate_share must be in (0, 1], got {ff_rate_share!r}")
        self.N, self.dt, self.variant, self.solver_name = N, float(dt), variant, solver
        if structure not in STRUCTURES:
            raise ConfigurationError(f"structure must be one of {STRUCTURES}, got {structure!r}")
        self.structure = structure
        for nm, v in (("ff_terminal_state", ff_terminal_state), ("fb_terminal_state", fb_terminal_state),
                      ("setpoint_integral", setpoint_integral), ("chi_band", chi_band), ("l1_pim", l1_pim)):
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (
                    np.isfinite(v) and v >= 0):
                raise ConfigurationError(f"{nm} must be a finite number >= 0, got {v!r}")
        self.ff_terminal_state, self.fb_terminal_state = float(ff_terminal_state), float(fb_terminal_state)
        self.setpoint_integral, self.chi_band, self.l1_pim = float(setpoint_integral), float(chi_band), float(l1_pim)
        from ..mpc import refine_options

        self.refine_tol, self.refine_slack = refine_options(refine_tol, refine_slack)
        self._setup_grid(ff_stage_steps, bool(ff_time_weighting))
        self.condensed = bool(condensed)
        self.fallback = check_fallback(fallback)
        self.fb_linearization = fb_linearization
        if fb_reference not in ("ff_prediction", "setpoint", "mixed"):
            raise ConfigurationError(f"fb_reference must be 'ff_prediction', 'setpoint' or 'mixed', got {fb_reference!r}")
        self.fb_reference = fb_reference
        if not (isinstance(relinearize_every, (int, np.integer)) and relinearize_every >= 1):
            raise ConfigurationError(f"relinearize_every must be an integer >= 1, got {relinearize_every!r}")
        self.relinearize_every = int(relinearize_every)
        if not (float(relinearize_tol) >= 0.0):
            raise ConfigurationError(f"relinearize_tol must be >= 0, got {relinearize_tol!r}")
        self.relinearize_tol = float(relinearize_tol)
        if resync_tol is not None and not (float(resync_tol) > 0.0):
            raise ConfigurationError(f"resync_tol must be > 0 or None, got {resync_tol!r}")
        self.resync_tol = None if resync_tol is None else float(resync_tol)
        self.weights = weights or AirpathWeights()
        self.u_lower = u_lower_default.copy() if u_lower is None else np.asarray(u_lower, float).reshape(2)
        self.u_upper = u_upper_default.copy() if u_upper is None else np.asarray(u_upper, float).reshape(2)
        if np.any(self.u_lower >= self.u_upper):
            raise ConfigurationError(f"u_lower {self.u_lower.tolist()} must be below u_upper {self.u_upper.tolist()}")
        self.rate_limit = np.array(rate_limit_default if rate_limit is None else rate_limit, dtype=float).reshape(2)
        if not np.all(self.rate_limit > 0):
            raise ConfigurationError(f"rate_limit must be > 0, got {self.rate_limit.tolist()}")
        self.ff_rate_share = float(ff_rate_share)
        self.delays = delays
        self.ff_model = build_airpath_model(params, dt=dt, n_sub=n_sub, delays=delays, feedback=False, jit=jit,
                                            n_fixed_point=n_fixed_point)
        self.fb_model = build_airpath_model(params, dt=dt, n_sub=n_sub, delays=delays, feedback=True, jit=jit,
                                            n_fixed_point=n_fixed_point)
        self.ocp_ff, self.ocp_fb = self._build_ocps()
        self._uidx = np.minimum(np.arange(N + 1), N - 1)
        # the airpath's own linearization state (the FF grid's LTV, the FB's shared tuple or own LTV)
        self._jac_ff: Any = None
        self._jac_fb: Any = None
        self._jac_ff_step: Any = None
        self._ff_A_seen: Any = None
        so = default_solver_options(solver)
        so.update(dict(solver_options or {}))
        if variant == "ipopt":
            so = {}
        self.solver_options = so
        self.ipopt_options = dict(ipopt_options or {})
        #: the feed-forward and the feedback controller (:class:`lmpc.LinearizedMPC`, or :class:`lmpc.NMPC`)
        self.ff_mpc = self._controller(self.ocp_ff, self._linearize_ff_grid if self.ff_grid else None,
                                       self.relinearize_tol, refine=True)
        #: None with ``structure="state_feedback"`` (no feedback OCP is solved)
        self.fb_mpc = None if structure == "state_feedback" else self._controller(
            self.ocp_fb, self._linearize_fb_shared if fb_linearization == "shared" else self._linearize_fb_own, None)
        self._ready = False

    def _controller(self, ocp, linearizer, jacobian_tol, refine: bool = False):
        """One sub-controller on ``ocp``: RTI with the airpath's backend options and Jacobian policy, or IPOPT.

        ``refine``: with the airpath's ``refine_tol`` (the FF's accuracy on demand).
        """
        if self.variant == "ipopt":
            from ..nmpc import NMPC

            # tol 1e-4 on IPOPT's scaled NLP error: at 1e-6 the feedback NLP (flat in the level of the
            # correction, guards with sub-gradients) hit max_iter on ~1/3 of the steps without a better plan
            opts: dict[str, Any] = {"tol": 1e-4, "max_iter": 200, "warm_start": True}
            opts.update(self.ipopt_options)
            return NMPC(ocp, fallback=self.fallback, **opts)
        from ..mpc import LinearizedMPC

        so: dict[str, Any] = {"max_iter": None}     # the backend's own iteration limit unless given
        so.update(self.solver_options)
        return LinearizedMPC(ocp, variant="rti", solver=self.solver_name, solver_options=so,
                             transcription="condensed" if self.condensed else "sparse", fallback=self.fallback,
                             jacobian_every=self.relinearize_every, jacobian_tol=jacobian_tol,
                             linearizer=linearizer, scaling=True,
                             refine_tol=self.refine_tol if refine else None, refine_slack=self.refine_slack)

    @classmethod
    def long_horizon(cls, **kw: Any) -> AirpathMPC:
        """Return an airpath MPC with the 1-s feed-forward horizon; keywords override.

        ``ff_stage_steps="long"`` and :meth:`AirpathWeights.long_horizon`.  Not the default: it settles p_im faster than the 0.2-s controller but chi
        slower, and loses the EGR loop on a WHTC window (docs/airpath.md).
        """
        kw.setdefault("ff_stage_steps", "long")
        kw.setdefault("weights", AirpathWeights.long_horizon())
        return cls(**kw)

    @classmethod
    def fast_tracking(cls, **kw: Any) -> AirpathMPC:
        """Return the airpath MPC that tracks both set-points fast: :data:`FAST_TRACKING`; keywords override.

        One MPC on the measured state (``structure="state_feedback"``) over the 1-s non-uniform grid
        (:data:`LONG_FF_STAGE_STEPS`), with :meth:`AirpathWeights.fast_tracking`, a soft chi band of 0.004 and
        a 1-norm on the p_im error (chosen on the airpath-steps grid, docs/airpath.md).
        """
        for k, v in FAST_TRACKING.items():
            kw.setdefault(k, v)
        kw.setdefault("weights", AirpathWeights.fast_tracking())
        return cls(**kw)

    @classmethod
    def stabilized(cls, **kw: Any) -> AirpathMPC:
        """Return the 0.2-s airpath MPC with the opt-in terminal costs and set-point integral; keywords override.

        ``ff_terminal_state=10``, ``fb_terminal_state=10``, ``setpoint_integral=0.1`` (docs/airpath.md, "Divergence
        of the default and the opt-in fix").  Not the default: the default's closed-loop results are kept.
        """
        for k, v in STABILIZED.items():
            kw.setdefault(k, v)
        return cls(**kw)

    # ------------------------------------------------------------------ set-up
    def _setup_grid(self, spec: Any, time_weighting: bool) -> None:
        """Return the feed-forward MPC's time grid (``ff_stage_steps``) and its index maps to the 20-ms grid."""
        if isinstance(spec, str) and spec == "long":
            spec = LONG_FF_STAGE_STEPS
        if spec is None:
            spec = [1] * self.N
        m = np.asarray(spec)
        if (m.ndim != 1 or m.size < 1 or m.dtype.kind not in "iu" or np.any(m < 1)):
            raise ConfigurationError(f"ff_stage_steps must be a sequence of integers >= 1 (20-ms steps per "
                                     f"stage), None or 'long', got {spec!r}")
        m = m.astype(int)
        self.ff_steps = m
        self._ff_key = grid_key(m)                          # for the caches of hold_stages and shift_grid
        self._ff_rep = np.repeat(np.arange(m.size), m)     # stage of every model step of the horizon
        self.N_ff = int(m.size)
        self.ff_grid = bool(np.any(m != 1))
        self.ff_time_weighting = time_weighting
        self._general = self.ff_grid or self.N_ff != self.N     # else the FF and FB share one 20-ms grid
        self._ff_t = np.concatenate([[0], np.cumsum(m)]).astype(int)        # boundaries in 20-ms steps
        self.H_ff = int(self._ff_t[-1])
        self._Nf = max(self.N, self.H_ff)                                   # fine preview length
        #: stage of the FF plan that covers 20-ms step j (j = 0..N)
        self._stage_of = np.minimum(np.searchsorted(self._ff_t, np.arange(self.N + 1), side="right") - 1,
                                    self.N_ff - 1)
        self._uidx_ff = np.minimum(np.arange(self.N_ff + 1), self.N_ff - 1)

    def _build_ocps(self):
        from ..ocp import OCP, Affine, Param

        w = self.weights
        Q = np.diag([w.q_pim, w.q_chi])
        m = self.ff_steps
        ff = OCP(self.ff_model.model, self.N_ff, self.dt, form="positional", name="airpath_ff", stage_steps=m)
        if self.ff_time_weighting and not ff.uniform:
            # output weight of boundary k+1 proportional to the length of stage k (a quadrature of the
            # continuous-time tracking cost)
            ff.add_tracking("y", Q, reference=Param("y_ref"), steps="path", step_weights=m.astype(float),
                            name="track")
        else:
            ff.add_tracking("y", Q, reference=Param("y_ref"), name="track")
        if w.terminal_ff > 1.0:
            ff.add_tracking("y", (w.terminal_ff - 1.0) * Q, reference=Param("y_ref"), steps="terminal",
                            name="terminal")
        ff.add_tracking("u", np.diag(w.s_u), reference=Param("u_ss"), name="target")
        if self.ff_terminal_state > 0:
            # terminal cost on the gas/turbo states' distance to the steady-state target's states
            ff.add_tracking("x", self.ff_terminal_state * _TERMINAL_Q,
                            reference=Param("x_ss"), index=_TERMINAL_STATES, steps="terminal", name="terminal_state")
        if self.l1_pim > 0:
            # a 1-norm on the p_im error (an LP epigraph): a push that does not fade with the error's size
            ff.add_l1(Affine(y=np.array([[1.0, 0.0]]), const=Param("pim_ref", scale=-1.0)), self.l1_pim,
                      steps="path", step_weights=m.astype(float) if self.ff_time_weighting else None, name="l1_pim")
        if self.chi_band > 0:
            # a soft band |chi - chi_ref| <= chi_band, L1 + quadratic penalty on the excess (an LP epigraph)
            ff.add_soft_bound(Affine(y=np.array([[0.0, 1.0]]), const=Param("chi_ref", scale=-1.0)),
                              -self.chi_band, self.chi_band, linear=_BAND_PENALTY[0], quadratic=_BAND_PENALTY[1],
                              name="chi_band")
        ff.set_rate_penalty(np.diag(w.r_ff))
        ff.set_input_bounds(self.u_lower, self.u_upper)
        r = self.ff_rate_share * self.rate_limit
        ff.set_rate_bounds(-r, r)
        fb = OCP(self.fb_model.model, self.N, self.dt, form="velocity", name="airpath_fb")
        fb.add_tracking("y", Q, reference=Param("y_ref"), name="track")
        if w.terminal_fb > 1.0:
            fb.add_tracking("y", (w.terminal_fb - 1.0) * Q, reference=Param("y_ref"), steps="terminal",
                            name="terminal")
        if np.any(w.s_fb > 0):
            fb.add_tracking("u", np.diag(w.s_fb), reference=0.0, name="level")
        if self.fb_terminal_state > 0:
            # terminal cost on the gas/turbo states' distance to the FF's predicted state at the FB's horizon
            fb.add_tracking("x", self.fb_terminal_state * _TERMINAL_Q,
                            reference=Param("x_ref"), index=_TERMINAL_STATES, steps="terminal", name="terminal_state")
        fb.set_rate_penalty(np.diag(w.r_fb))
        fb.set_input_bounds(Param("u_lo"), Param("u_hi"))
        fb.set_rate_bounds(Param("du_lo"), Param("du_hi"))
        return ff, fb

    def config(self) -> dict[str, Any]:
        """Return the configuration (for run manifests)."""
        return {"controller": "AirpathMPC", "N": self.N, "dt": self.dt, "variant": self.variant,
                "ff_stage_steps": self.ff_steps.tolist(), "ff_time_weighting": self.ff_time_weighting,
                "solver": self.solver_name, "condensed": self.condensed, "delays": self.delays,
                "n_sub": self.ff_model.n_sub, "fb_linearization": self.fb_linearization,
                "fb_reference": self.fb_reference, "fallback": self.fallback,
                "relinearize_every": self.relinearize_every, "relinearize_tol": self.relinearize_tol,
                "resync_tol": self.resync_tol, "ff_terminal_state": self.ff_terminal_state,
                "fb_terminal_state": self.fb_terminal_state,
                "setpoint_integral": self.setpoint_integral, "structure": self.structure,
                "chi_band": self.chi_band, "l1_pim": self.l1_pim, "refine_tol": self.refine_tol,
                "refine_slack": self.refine_slack, "weights": self.weights.to_dict(), "u_lower": self.u_lower.tolist(), "u_upper": self.u_upper.tolist(),
                "rate_limit_per_step": self.rate_limit.tolist(), "ff_rate_share": self.ff_rate_share,
                "solver_options": {k: v for k, v in self.solver_options.items()},
                "model_hash": self.ff_model.model_hash()}

    @staticmethod
    def _engine_state(measurement: Mapping[str, Any]) -> np.ndarray:
        from ..engine.model import STATE_NAMES

        if "x" in measurement:
            x = np.asarray(measurement["x"], dtype=float).reshape(-1)
        else:
            try:
                x = np.array([float(measurement[n]) for n in STATE_NAMES])
            except KeyError as e:
                raise ConfigurationError(f"measurement must hold 'x' (8 engine states) or the state names "
                                         f"{STATE_NAMES}; missing {e}") from None
        if x.shape != (8,):
            raise DimensionError(f"measurement['x'] must have shape (8,), got {x.shape}")
        if not _finite(x):
            raise ConfigurationError(f"measurement['x'] must be finite, got {x.tolist()}")
        return x

    def reset(self, measurement: Mapping[str, Any], references: Mapping[str, Any] | None = None, *,
              u0: Any = None) -> None:
        """Start from a measured operating point.

        ``u0`` (or ``measurement["u_egr"], measurement["u_vgt"]``, else the actuator states) is the command
        assumed applied for all past samples; it fills the delay states and starts both plans (the state
        held, ``u0`` held for the feed-forward, no correction for the feedback).
        """
        x8 = self._engine_state(measurement)
        if u0 is None:
            if "u_egr" in measurement and "u_vgt" in measurement:
                u0 = (measurement["u_egr"], measurement["u_vgt"])
            else:
                u0 = (x8[5], x8[7])
        u0 = np.clip(np.asarray(u0, dtype=float).reshape(2), self.u_lower, self.u_upper)
        N = self.N
        am = self.ff_model
        self._hist_e = np.full(max(am.D_egr, 1), u0[0])
        self._hist_v = np.full(max(am.D_vgt, 1), u0[1])
        x = am.augment(x8, self._hist_e, self._hist_v)
        self.x_ff = x.copy()
        self.u_ff_prev = u0.copy()
        self.u_fb_prev = np.zeros(2)
        self.u_prev = u0.copy()
        self.x_prev = x.copy()
        self.d_prev = None
        self._X_ff, self._U_ff = np.tile(x, (self.N_ff + 1, 1)), np.tile(u0, (self.N_ff, 1))
        self._X_fb, self._U_fb = np.tile(x, (N + 1, 1)), np.zeros((N, 2))
        self.ff_mpc.reset(u_prev=u0)
        self.ff_mpc.resync(plan=(self._X_ff, self._U_ff))
        if self.fb_mpc is not None:
            self.fb_mpc.reset(x0=x, u_prev=self.u_fb_prev)
            self.fb_mpc.resync(plan=(self._X_fb, self._U_fb))
        self._jac_ff = self._jac_fb = None     # the airpath's own linearizations (grid, shared, own)
        self._ff_A_seen = None
        self.target = np.concatenate([x8[:5], u0])
        self._target_init = True
        self.k = 0
        self._sp_int = np.zeros(2)         # the set-point error integral of ``setpoint_integral``
        self._sp_ok = True
        self._ready = True

    # ------------------------------------------------------------------ one step
    def _setpoint_integral_step(self, x8: np.ndarray, r0: np.ndarray, d0: np.ndarray) -> np.ndarray:
        r"""Advance and return the integral of the set-point error that shifts the controller's set-points.

        :math:`I \leftarrow I + k_I\,\Delta t\,(r - y(x))` with :math:`y(x)` the prediction model's outputs at the
        measured state (``setpoint_integral`` = :math:`k_I` [1/s]); the steady-state target, the feed-forward and
        (through the FF prediction) the feedback then aim at :math:`r + I`.  Frozen (anti-windup) while the last
        steady-state target (of :math:`r + I`) was unreachable inside the actuator box, and clipped to
        :data:`_INTEGRAL_LIMIT`.
        """
        if self._sp_ok:
            x = self.ff_model.augment(x8, self._hist_e, self._hist_v)
            y = np.asarray(self.ff_model.model.output_values(x[None], self.u_prev[None], d0[None]))[0]
            e = r0 - y
            e[np.abs(e) > _INTEGRAL_BAND] = 0.0           # conditional integration: near the set-point only
            self._sp_int = np.clip(self._sp_int + self.setpoint_integral * self.dt * e, -_INTEGRAL_LIMIT,
                                   _INTEGRAL_LIMIT)
        return self._sp_int

    def _ff_refs(self, y_ref: np.ndarray, u_ss: np.ndarray, d: np.ndarray) -> dict[str, Any]:
        """Return the feed-forward controller's references (``x_ss``: the target's gas/turbo states, with ``ff_terminal_state``)."""
        refs = {"y_ref": y_ref, "u_ss": u_ss, "d": d}
        if self.ff_terminal_state > 0:
            refs["x_ss"] = self.target[_TERMINAL_STATES]
        if self.l1_pim > 0:
            refs["pim_ref"] = y_ref[:, 0]
        if self.chi_band > 0:
            refs["chi_ref"] = y_ref[:, 1]
        return refs

    @staticmethod
    def _resync_scale(x: np.ndarray) -> np.ndarray:
        """Return the deviation scales of the gas/turbo states for the re-sync test.

        3 kPa on ``p_im``, 6 kPa on ``p_em``, 0.01 on the O2 fractions, 3 % of the turbo speed.
        """
        sc = _RESYNC_SCALE.copy()
        sc[4] = max(0.03 * abs(float(x[4])), 100.0)
        return sc

    def _resync(self, x: np.ndarray) -> None:
        r"""Re-sync the feed-forward internal model to the measured state ``x`` (augmented), bumplessly.

        The feed-forward MPC runs on its own prediction :math:`\hat x^{ff}`; the feedback MPC tracks that
        prediction and integrates the model error.  When the prediction has drifted far from the plant
        (strong transients, unreachable set-points) the feedback tracks a trajectory the plant cannot
        follow and winds up (the VGT driven open against the feed-forward).  The internal model then
        restarts from the measurement (whose delay states hold the applied commands), the accumulated
        feedback correction is folded into the feed-forward plan and the feedback restarts from zero, so
        the applied command is unchanged (:meth:`lmpc.LinearizedMPC.resync` of both controllers).
        """
        self.x_ff = x.copy()
        corr = self._U_fb[np.minimum(self._ff_t[:-1], self.N - 1)] if self._general else self._U_fb
        self._U_ff = np.minimum(np.maximum(self._U_ff + corr, self.u_lower), self.u_upper)
        self._X_ff = np.tile(x, (self.N_ff + 1, 1))
        self._U_fb = np.zeros_like(self._U_fb)
        self.u_ff_prev = self.u_prev.copy()
        self.u_fb_prev = np.zeros(2)
        if self.d_prev is not None:
            self.d_prev = np.concatenate([self.d_prev[:2], self.u_prev])
        self.ff_mpc.resync(plan=(self._X_ff, self._U_ff), u_prev=self.u_ff_prev)
        if self.fb_mpc is not None:         # (the composition only: state feedback never re-syncs)
            self.fb_mpc.resync(plan=(self._X_fb, self._U_fb), u_prev=self.u_fb_prev, d_prev=self.d_prev)
        self._jac_ff = self._jac_fb = None

    # ------------------------------------------------------------------ the airpath's linearizations
    def _linearize_ff_grid(self, X: np.ndarray, U: np.ndarray, params: Mapping[str, Any], refresh: bool):
        """Return the feed-forward controller's ``linearizer`` on a non-uniform grid (:meth:`_linearize_grid`)."""
        return self._linearize_grid(X, U, params["d"], refresh), not refresh

    def _linearize_fb_shared(self, X: np.ndarray, U: np.ndarray, params: Mapping[str, Any], refresh: bool):
        """Return the feedback controller's ``linearizer`` with ``fb_linearization="shared"``.

        The feed-forward controller's linearization of this step reused (:meth:`_linearize_fb`, :meth:`_linearize_fb_grid`);
        when the feed-forward did not linearize at this step (a forced failure), the feedback model's own.
        """
        lin_ff = self.ff_mpc.last_linearization
        D = params["d"]
        if lin_ff is None:
            self._jac_fb = None
            return linearize(self.fb_model.model, X, U, D, outputs=True), False
        if self._general:
            return self._linearize_fb_grid(lin_ff, X, U, D)
        return self._linearize_fb(lin_ff, X, U, D)

    def _linearize_fb_own(self, X: np.ndarray, U: np.ndarray, params: Mapping[str, Any], refresh: bool):
        """Return the feedback controller's ``linearizer`` with ``fb_linearization="own"``.

        The feedback model linearized along the feedback plan, its Jacobians refreshed when the feed-forward controller's are
        (one Jacobian schedule for both), the values ``F``, ``Y`` always along the plan.
        """
        lin_ff = self.ff_mpc.last_linearization
        ff_A = None if lin_ff is None else lin_ff.A
        relin = self._jac_fb is None or ff_A is None or ff_A is not self._ff_A_seen
        self._ff_A_seen = ff_A
        model, D = self.fb_model.model, params["d"]
        if relin:
            lin = self._jac_fb = linearize(model, X, U, D, outputs=True)
            return lin, False
        old = self._jac_fb
        F = model.step_values(X[:self.N], U, D).copy()
        idx = self._uidx
        Y = model.output_values(X, U[idx], D[idx]).copy()
        return LTVTrajectory(X=X, U=U, D=D, F=F, A=old.A, B=old.B, E=old.E, c=affine_term(F, old.A, old.B, X, U),
                             Y=Y, Cx=old.Cx, Cu=old.Cu, Cd=old.Cd), True

    def _linearize_fb(self, lin_ff, Xb: np.ndarray, Ub: np.ndarray, Dfb: np.ndarray):
        """Return the feedback model's linearization from the feed-forward one and whether it is the previous one.

        One 20-ms grid; "previous": the Jacobians are those of the previous step.  :math:`A` shared, :math:`E` the FF's ``[E, B]`` (the
        feed-forward command is a disturbance of the feedback model), the outputs expanded at the feedback
        plan.
        """
        jf = self._jac_fb
        same = jf is not None and jf[0] is lin_ff.A
        if not same:     # the FF Jacobians changed: rebuild E, Cd
            jf = self._jac_fb = (lin_ff.A, np.concatenate([lin_ff.E, lin_ff.B], axis=2),
                                 np.concatenate([lin_ff.Cd, lin_ff.Cu], axis=2))
        # outputs are expanded at the feedback plan: shift the constant accordingly
        Yfb = lin_ff.Y + np.matmul(lin_ff.Cx, (Xb - lin_ff.X)[:, :, None])[:, :, 0]
        return LTVTrajectory(X=Xb, U=Ub, D=Dfb, F=lin_ff.F, A=lin_ff.A, B=lin_ff.B, E=jf[1], c=lin_ff.c,
                             Y=Yfb, Cx=lin_ff.Cx, Cu=lin_ff.Cu, Cd=jf[2]), same


    def _linearize_grid(self, X: np.ndarray, U: np.ndarray, D: np.ndarray, relin: bool) -> LTVTrajectory:
        r"""Return the FF model on its non-uniform grid: stage ``k`` is the 20-ms model applied ``m_k`` times.

        The expansion trajectory is the nonlinear rollout of the shifted input plan from the internal
        model state ``X[0]`` (one sequential call over the 20-ms steps of the horizon), so the stage
        values :math:`F_k = f^{m_k}(\bar x_k, \bar u_k, d_k) = \bar x_{k+1}` are exact and the expansion
        states are always states the model can reach (an RTI along a far-off interpolated plan gave
        negative pressures on a large set-point step).  The stage Jacobians are those of the first 20-ms
        step of each stage held through it, :math:`A_k = A^{m_k}`, :math:`B_k = \sum_{j<m_k} A^j B` (same for
        :math:`E`), evaluated at a relinearization only (one Jacobian per stage) and frozen in between
        as on the uniform grid; only the sensitivities are approximate, not the prediction through the
        expansion point.
        """
        model = self.ff_model.model
        t = self._ff_t
        rep = self._ff_rep
        Xf = model.rollout_values(X[0], U[rep], D[rep])
        Xn = np.empty_like(X)
        Xn[0] = X[0]
        Xn[1:] = Xf[t[1:] - 1]
        F = Xn[1:]
        old = self._jac_ff
        if relin or old is None:
            _, A1, B1, E1 = (np.array(a, dtype=float) for a in model.jacobians(Xn[:self.N_ff], U, D))
            A, B, E = hold_stages(A1, B1, E1, self._ff_key)
            Y, Cx, Cu, Cd = (np.array(v, dtype=float) for v in model.output_jacobians(Xn, U[self._uidx_ff],
                                                                                   D[self._uidx_ff]))
            self._jac_ff_step = (A1, B1, E1)
        else:
            A, B, E, Cx, Cu, Cd = old.A, old.B, old.E, old.Cx, old.Cu, old.Cd
            Y = model.output_values(Xn, U[self._uidx_ff], D[self._uidx_ff]).copy()
        lin = LTVTrajectory(X=Xn, U=U, D=D, F=F, A=A, B=B, E=E, c=affine_term(F, A, B, Xn, U), Y=Y, Cx=Cx, Cu=Cu,
                            Cd=Cd)
        if relin or old is None:
            self._jac_ff = lin
        return lin

    def _linearize_fb_grid(self, lin_ff, Xb: np.ndarray, Ub: np.ndarray, Dfb: np.ndarray):
        """Return the feedback model's 20-ms linearization when the FF runs on another grid.

        The 20-ms step Jacobians of the FF stage covering each step (those at the FF stage start; one per 20-ms step while
        the stages are one step long), the outputs evaluated along the feedback plan.
        """
        N = self.N
        jf = self._jac_fb
        same = jf is not None and jf[0] is lin_ff.A
        if not same:
            A1, B1, E1 = self._jac_ff_step if self.ff_grid else (lin_ff.A, lin_ff.B, lin_ff.E)
            j, jy = self._stage_of[:N], self._stage_of
            jf = self._jac_fb = (lin_ff.A, A1[j], B1[j], np.concatenate([E1[j], B1[j]], axis=2), lin_ff.Cx[jy],
                                 lin_ff.Cu[jy], np.concatenate([lin_ff.Cd[jy], lin_ff.Cu[jy]], axis=2))
        idx = self._uidx
        Y = self.ff_model.model.output_values(Xb, Ub[idx], Dfb[idx, :2]).copy()     # outputs: state only
        F0 = np.zeros((N, Xb.shape[1]))
        return LTVTrajectory(X=Xb, U=Ub, D=Dfb, F=F0, A=jf[1], B=jf[2], E=jf[3], c=F0, Y=Y, Cx=jf[4], Cu=jf[5],
                             Cd=jf[6]), same

    def _sub_step(self, mpc, tag: str, measurement: np.ndarray, refs: dict, plan: tuple, u_last: np.ndarray,
                  tm: dict, info: dict, events: list):
        """Run one step of a sub-controller; return ``(X, U, status, iterations)``, the plan of this step.

        On a failure the plan is the previous one shifted, or ``u_last`` held, as the controller's fallback
        applied it.
        """
        try:
            st = mpc.step(measurement, refs)
        except SolverError as e:
            raise SolverError(f"airpath {tag}: {e}") from e
        for ph in ("prepare", "linearize", "update", "solve"):
            tm[ph] += st.timings.get(ph, 0.0)
        if "exception" in st.info:
            info[f"{tag}_exception"] = st.info["exception"]
        if st.info.get("refined"):
            info[f"{tag}_refined"] = True
        if st.plan:
            return st.plan["x"], st.plan["u"], str(st.status), st.iterations
        events.append(f"{tag}:{st.fallback}")
        X, U = plan
        grid = tag == "ff" and self.ff_grid
        Xs, Us = shift_grid(X, U, self._ff_key, measurement) if grid else shift(X, U, measurement)
        if st.fallback != "shift":
            Us = np.tile(u_last, (U.shape[0], 1))
        return Xs, Us, str(st.status), st.iterations

    def _feedback_step(self, x, X_ff, U_ff, D, D_ff, y_ref, tm, info, events):
        """Solve the feedback rate-based MPC on the measured state ``x`` around the FF plan; return its plan."""
        N, am = self.N, self.ff_model
        U_ff_fb = U_ff[self._stage_of[:N]] if self._general else U_ff      # the FF plan on the 20-ms grid
        Dfb = np.concatenate([D, U_ff_fb], axis=1)
        dU_ff = np.empty_like(U_ff_fb)
        dU_ff[0] = U_ff_fb[0] - self.u_ff_prev
        np.subtract(U_ff_fb[1:], U_ff_fb[:-1], out=dU_ff[1:])
        r = self.rate_limit
        if self.fb_reference in ("ff_prediction", "mixed"):
            if self._general:    # the FF prediction at its stage boundaries, interpolated on the 20-ms grid
                idx = self._uidx_ff
                Yb = am.model.output_values(X_ff, U_ff[idx], D_ff[idx])
                jj = np.arange(N + 1)
                y_fb_ref = np.column_stack([np.interp(jj, self._ff_t, Yb[:, 0]), np.interp(jj, self._ff_t, Yb[:, 1])])
            else:
                idx = self._uidx
                y_fb_ref = am.model.output_values(X_ff, U_ff[idx], D[idx]).copy()
            if self.fb_reference == "mixed":          # chi from the set-point, p_im from the FF prediction
                y_fb_ref[:, 1] = y_ref[:N + 1, 1]
        else:
            y_fb_ref = y_ref[:N + 1]
        U_bd = U_ff[:N]      # (as before the composition: the FF plan's first N stages, not U_ff_fb)
        refs_fb = {"y_ref": y_fb_ref, "u_lo": self.u_lower - U_bd, "u_hi": self.u_upper - U_bd,
                   "du_lo": -r - dU_ff, "du_hi": r - dU_ff, "d": Dfb}
        if self.fb_terminal_state > 0:       # the FF's predicted gas/turbo state at the end of the FB horizon
            refs_fb["x_ref"] = (np.array([np.interp(N, self._ff_t, X_ff[:, i]) for i in _TERMINAL_STATES])
                                if self._general else X_ff[N, _TERMINAL_STATES])
        self._d_fb0 = Dfb[0].copy()
        return self._sub_step(self.fb_mpc, "fb", x, refs_fb, (self._X_fb, self._U_fb), self.u_fb_prev, tm, info,
                              events)

    def step(self, measurement: Mapping[str, Any], references: Mapping[str, Any]) -> ControlStep:
        """One sample (20 ms): solve the feed-forward and the feedback OCP, return ``u = u_ff + u_fb``.

        ``references``: ``p_im_ref`` [kPa], ``chi_ref`` [-], ``n_e`` [rpm], ``w_inj`` [mg/stroke], each a
        scalar (held over the horizon) or a preview array (the last value held).
        """
        t_start = time.perf_counter()
        m0 = BufferedFunction.seconds
        if not self._ready:
            self.reset(measurement, references)
        x8 = self._engine_state(measurement)
        N, Nf = self.N, self._Nf
        y_ref = np.empty((Nf + 1, 2))
        D1 = np.empty((Nf + 1, 2))
        try:
            _fill_horizon(y_ref[:, 0], references["p_im_ref"], Nf, "p_im_ref")
            _fill_horizon(y_ref[:, 1], references["chi_ref"], Nf, "chi_ref")
            _fill_horizon(D1[:, 0], references["n_e"], Nf, "n_e")
            _fill_horizon(D1[:, 1], references["w_inj"], Nf, "w_inj")
        except KeyError as e:
            raise ConfigurationError(f"references must hold 'p_im_ref', 'chi_ref', 'n_e', 'w_inj'; missing {e}") from None
        if self.setpoint_integral > 0:        # offset-free: the integrated set-point error shifts the set-points
            y_ref += self._setpoint_integral_step(x8, y_ref[0].copy(), D1[0])
        D = D1[:N]
        tm = {"target": 0.0, "prepare": 0.0, "linearize": 0.0, "update": 0.0, "solve": 0.0}
        am = self.ff_model
        x = am.augment(x8, self._hist_e, self._hist_v)
        info: dict[str, Any] = {}
        events: list[str] = []

        # ---------------- steady-state target of the set-points (Gauss-Newton, warm-started)
        t0 = time.perf_counter()
        s_t, res_t, it_t = am.steady_target(self.target, D1[Nf, 0], D1[Nf, 1], y_ref[Nf, 0], y_ref[Nf, 1], self.u_lower,
                                            self.u_upper, max_iter=30 if self._target_init else 2)
        if not (res_t < 1e-2):
            # the warm start can be stuck far away (e.g. after an unreachable full-load set-point): retry
            # from the measured operating point and keep the better of the two
            s_m, res_m, it_m = am.steady_target(np.concatenate([x8[:5], self.u_prev]), D1[Nf, 0], D1[Nf, 1],
                                                y_ref[Nf, 0], y_ref[Nf, 1], self.u_lower, self.u_upper,
                                                max_iter=4)
            if _finite(s_m) and (res_m < 0.5 * res_t or not _finite(s_t)):
                s_t, res_t, it_t = s_m, res_m, it_t + it_m
        if _finite(s_t):
            self.target = s_t
        self._target_init = False
        u_ss = self.target[5:].copy()
        tm["target"] = time.perf_counter() - t0
        reachable = bool(res_t < 1e-2)
        if self.setpoint_integral > 0:
            self._sp_ok = reachable
            info["setpoint_integral"] = self._sp_int.copy()

        single = self.structure == "state_feedback"
        if single:          # one positional MPC on the measured state: no internal model, no feedback MPC
            self.x_ff = x
        # ---------------- re-sync the internal model to the measurement when it drifted away
        elif self.resync_tol is not None:
            dev = float(np.max(np.abs(self.x_ff[:5] - x[:5]) / self._resync_scale(x)))
            info["ff_model_deviation"] = dev
            if dev > self.resync_tol:
                self._resync(x)
                info["ff_resync"] = True

        # ---------------- feed-forward MPC on the internal model (the controller's measurement: x_ff)
        if self._general:        # the FF on its own grid: references and disturbances at its stage boundaries
            D_ff, y_ref_ff = D1[self._ff_t[:-1]], y_ref[self._ff_t]
        else:
            D_ff, y_ref_ff = D, y_ref
        X_ff, U_ff, ff_status, ff_iter = self._sub_step(
            self.ff_mpc, "ff", self.x_ff, self._ff_refs(y_ref_ff, u_ss, D_ff),
            (self._X_ff, self._U_ff), self.u_ff_prev, tm, info, events)
        U_ff = np.minimum(np.maximum(U_ff, self.u_lower), self.u_upper)
        self._X_ff, self._U_ff = X_ff, U_ff
        u_ff0 = U_ff[0]

        # ---------------- feedback rate-based MPC on the measured state
        if single:
            X_fb, U_fb, fb_status, fb_iter = self._X_fb, self._U_fb, "optimal", 0
        else:
            X_fb, U_fb, fb_status, fb_iter = self._feedback_step(x, X_ff, U_ff, D, D_ff, y_ref, tm, info, events)
        self._X_fb, self._U_fb = X_fb, U_fb
        r = self.rate_limit

        # ---------------- apply: project onto bounds and rate limits (a safety net; inactive when solved)
        u_raw = u_ff0 + U_fb[0]
        u = np.minimum(np.maximum(u_raw, np.maximum(self.u_lower, self.u_prev - r)),
                       np.minimum(self.u_upper, self.u_prev + r))
        if not _finite(u):
            u = self.u_prev.copy()
            events.append("nonfinite:hold")
        projected = not (abs(u[0] - u_raw[0]) <= 1e-6 and abs(u[1] - u_raw[1]) <= 1e-6)   # NaN: True
        u_fb0 = u - u_ff0
        if self.fb_mpc is not None:
            self.fb_mpc.set_applied_input(u_fb0)       # the correction that reached the plant
            self.d_prev = self._d_fb0
        # advance the internal feed-forward model (the composition's; state feedback restarts from the
        # measurement), the delay states and the memories
        if not single:
            self.x_ff = am.model.step(self.x_ff, u_ff0, D[0])     # its delay states record the FF commands
            if not _finite(self.x_ff):
                self.x_ff = x.copy()
                events.append("ff_model:reset")
        self.x_prev = x
        self.u_ff_prev = u_ff0.copy()
        self.u_fb_prev = u_fb0.copy()
        self.u_prev = u.copy()
        for h, v, D_ in ((self._hist_e, u[0], am.D_egr), (self._hist_v, u[1], am.D_vgt)):
            if D_:
                h[1:] = h[:-1].copy()
                h[0] = v
        self.k += 1
        tm["model"] = BufferedFunction.seconds - m0
        tm["total"] = time.perf_counter() - t_start
        statuses = (ff_status, fb_status)
        status = "optimal" if all(s == "optimal" for s in statuses) else next(
            (s for s in statuses if s not in _USABLE), "inaccurate")
        sat = (u <= self.u_lower + 1e-6) | (u >= self.u_upper - 1e-6)
        info.update({"target_u": u_ss, "target_residual": res_t, "target_iterations": it_t,
                     "target_status": "reachable" if reachable else "unreachable", "ff_status": ff_status,
                     "fb_status": fb_status, "ff_iterations": ff_iter, "fb_iterations": fb_iter,
                     "u_ff": u_ff0.copy(), "u_fb": u_fb0.copy(), "saturated": sat, "projected": projected,
                     "events": events})
        return ControlStep(u=u, status=status, fallback=";".join(events) or None, iterations=ff_iter + fb_iter,
                           timings=tm, plan={"u_ff": U_ff, "u_fb": U_fb, "x_ff": X_ff, "x_fb": X_fb}, info=info)


#: the named airpath controllers of :func:`make_airpath`; the closed loops use the first unless
#: ``$LMPC_AIRPATH_PRESET`` names another (:func:`default_airpath_preset`)
AIRPATH_PRESETS = ("fast", "paper", "stabilized", "long")


def default_airpath_preset() -> str:
    """Return the closed loops' airpath preset: ``$LMPC_AIRPATH_PRESET`` if set, else ``"fast"``.

    ``LMPC_AIRPATH_PRESET=paper lmpc bench realtime`` reruns a benchmark with the paper's composition, as the
    figures measured before fast_tracking became the default were.
    """
    import os

    p = os.environ.get("LMPC_AIRPATH_PRESET", "").strip() or AIRPATH_PRESETS[0]
    if p not in AIRPATH_PRESETS:
        raise ConfigurationError(f"environment variable LMPC_AIRPATH_PRESET must be one of {AIRPATH_PRESETS}, got {p!r}")
    return p


def preset_weights(preset: str) -> AirpathWeights:
    """Return the weights a preset of :func:`make_airpath` starts from (a case file's unset weights keep them)."""
    if preset not in AIRPATH_PRESETS:
        raise ConfigurationError(f"airpath preset must be one of {AIRPATH_PRESETS}, got {preset!r}")
    return {"fast": AirpathWeights.fast_tracking, "long": AirpathWeights.long_horizon}.get(preset, AirpathWeights)()


def make_airpath(preset: str | None = None, **kw: Any) -> AirpathMPC:
    """Return the airpath MPC of a preset; keywords override the preset's options.

    The closed loops (:func:`lmpc.sim.loop.run_closed_loop`, ``lmpc reproduce``, ``lmpc diagnose``, the real-time
    runner) build their default airpath controller here.  Presets (docs/airpath.md); ``None``:
    :func:`default_airpath_preset`:

    * ``"fast"`` (default): :meth:`AirpathMPC.fast_tracking`, one MPC on the measured state over a 1-s grid
      that tracks both set-points fast;
    * ``"paper"``: ``AirpathMPC()``, the paper's feed-forward MPC + feedback rate-based MPC (0.2 s);
    * ``"stabilized"``: :meth:`AirpathMPC.stabilized`; ``"long"``: :meth:`AirpathMPC.long_horizon`.
    """
    makers: dict[str, Callable[..., AirpathMPC]] = {"fast": AirpathMPC.fast_tracking, "paper": AirpathMPC,
                                                    "stabilized": AirpathMPC.stabilized, "long": AirpathMPC.long_horizon}
    preset = default_airpath_preset() if preset is None else preset
    if preset not in makers:
        raise ConfigurationError(f"airpath preset must be one of {AIRPATH_PRESETS}, got {preset!r}")
    return makers[preset](**kw)
