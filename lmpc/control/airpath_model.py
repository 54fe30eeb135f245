r"""Control-oriented airpath model: the engine equations discretized at the airpath sample time.

State, input, disturbance and output of the prediction model (sample time :math:`T_s`, default 20 ms):

.. math::

    x = [\underbrace{p_{im},\ p_{em},\ X_{Oim},\ X_{Oem},\ \omega_t}_{\text{gas/turbo}},\
         \underbrace{\tilde u_{egr1},\ \tilde u_{egr2},\ \tilde u_{vgt}}_{\text{actuators}},\
         \underbrace{u_{egr,k-1},\dots,u_{egr,k-D_e},\ u_{vgt,k-1},\dots,u_{vgt,k-D_v}}_{\text{delay states}}]

    u = [u_{egr},\ u_{vgt}]\ [\%],\qquad d = [N_e\ [\mathrm{rpm}],\ w_{inj}\ [\mathrm{mg/stroke}]],\qquad
    y = [p_{im}\ [\mathrm{kPa}],\ \chi_{egr}\ [-]].

**Discretization.**  :math:`x_{k+1} = F(x_k, u_k, d_k)` is :math:`n_{sub}` classical RK4 sub-steps of
:math:`h = T_s/n_{sub}` (default 4 x 5 ms, exactly the plant's integrator step) of the *same* right-hand
side as the plant, :func:`lmpc.engine.model.engine_rhs` evaluated with CasADi operations, so the
Jacobians :math:`A = \partial F/\partial x`, :math:`B = \partial F/\partial u`,
:math:`E = \partial F/\partial d` are exact (AD), from the same source as the plant.

**Transport delays as delay states** (``delays="states"``, the default).  The plant delays the EGR
command by :math:`\tau_e = 65` ms and the VGT command by :math:`\tau_v = 40` ms (whole plant steps).  A
command issued at :math:`t_k` and held for :math:`T_s` reaches the actuator lag during sub-step
:math:`j` (time :math:`t_k + jh`) as the command of sample

.. math::

    m_j = \left\lfloor \frac{jh - \tau}{T_s} \right\rfloor \le 0 ,

i.e. :math:`u_{k+m_j}`.  The delay states are the shift register :math:`[u_{k-1}, \dots, u_{k-D}]` with
:math:`D = \max_j(-m_j)`: at 20 ms / 5 ms sub-steps :math:`D_e = 4` for the EGR (the first sub-step
sees :math:`u_{k-4}`, the others :math:`u_{k-3}`: 65 ms exactly) and :math:`D_v = 2` for the VGT
(:math:`u_{k-2}` in every sub-step: 40 ms exactly).  With 4 sub-steps the prediction model therefore
reproduces the plant's delay lines and RK4 steps exactly (the plant only adds the integrator-limit
clipping).  The delay states are not measured: they are the controller's own record of the commands
it applied (:meth:`AirpathModel.augment`).  With ``delays="none"`` the commands act at once (``nx = 8``)
and the delays are a model error that the feedback must absorb.

**Feedback form** (``feedback=True``).  The rate-based feedback MPC adds a correction :math:`u^{fb}` to
the feed-forward plan :math:`u^{ff}`; its model takes the correction as input and the feed-forward
command as a (previewed) measured disturbance,

.. math::

    x_{k+1} = F\big(x_k,\ u^{fb}_k + u^{ff}_k,\ [N_e, w_{inj}]_k\big),\qquad
    u = u^{fb},\quad d = [N_e,\ w_{inj},\ u^{ff}_{egr},\ u^{ff}_{vgt}],

and its delay states hold the total commands :math:`u^{ff} + u^{fb}` (what the plant received).

**Guards.**  The hard min/max guards of the plant are kept (the model *is* the plant's equations); their
sub-gradients are what AD returns.  Two regions where that makes the Jacobian useless are kept out of
the airpath problem by its bounds rather than by smoothing: the EGR valve area is flat above 80.06 %
(so the EGR command is bounded to 0-80 %), and :math:`\Pi_{egr}` saturates at 1 when
:math:`p_{im} \ge p_{em}` (no EGR flow, zero gain of the EGR valve; there the VGT still acts on both
outputs, and the RTI linearization along the plan recovers the gain as soon as :math:`p_{em} > p_{im}`).
The integrator-limit clipping of the plant is left out of the prediction model (it is never active in
the airpath operating range).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..signals import SignalSpec

__all__ = ["AirpathModel", "build_airpath_model", "delay_schedule", "ENGINE_STATE_NOMINALS"]

#: nominal magnitudes of the 8 engine states (QP scaling)
ENGINE_STATE_NOMINALS = (1.5e5, 1.5e5, 0.2, 0.1, 6000.0, 50.0, 50.0, 50.0)
DELAY_MODES = ("states", "none")


def delay_schedule(tau: float, dt: float, n_sub: int) -> tuple[int, list[dict[int, float]]]:
    r"""Delay states and the per-sub-step command weights of a transport delay ``tau`` [s].

    Sub-step ``j`` covers :math:`[jh, (j+1)h)` (``h = dt/n_sub``) after :math:`t_k`; the delayed command
    acting there is the time average over the window :math:`[jh-\tau, (j+1)h-\tau)` of the held commands,
    ``sum_m w[j][m] u_{k+m}`` (``m <= 0``, weights = overlap fractions).  With ``h`` equal to the plant step
    and ``tau`` a multiple of it every window lies in one sample (one weight 1: exact).  Returns
    ``(D, w)`` with ``D = max(-m)`` delay states :math:`[u_{k-1},\dots,u_{k-D}]`.
    """
    h = dt / n_sub
    w: list[dict[int, float]] = []
    D = 0
    for j in range(n_sub):
        a, b = (j * h - tau) / dt, ((j + 1) * h - tau) / dt
        wj: dict[int, float] = {}
        m = int(math.floor(a + 1e-9))
        while m < b - 1e-9:
            ov = min(b, m + 1) - max(a, m)
            if ov > 1e-9:
                wj[min(m, 0)] = wj.get(min(m, 0), 0.0) + ov / (b - a)
            m += 1
        w.append(wj)
        D = max(D, -min(wj))
    return D, w


@dataclass
class AirpathModel:
    """The discrete airpath model and its bookkeeping (see the module docstring).

    Attributes
    ----------
    model : lmpc.models.CasadiModel
        ``x+ = F(x, u, d)``, ``y = h(x)``; satisfies the DiscreteModel protocol.
    dt, n_sub : sample time [s] and RK4 sub-steps.
    delays : ``"states"`` or ``"none"``.
    D_egr, D_vgt : number of delay states of each actuator.
    feedback : whether the input is the feedback correction (``d`` then also holds ``u_ff``).
    """

    model: Any
    dt: float
    n_sub: int
    delays: str
    D_egr: int
    D_vgt: int
    feedback: bool
    tau_s: tuple[float, float]
    schedule: dict[str, list[dict[int, float]]] = field(default_factory=dict)
    target_function: Any = None

    @property
    def nx(self) -> int:
        """Number of states of the prediction model."""
        return self.model.nx

    def augment(self, x_engine: np.ndarray, egr_history: np.ndarray, vgt_history: np.ndarray) -> np.ndarray:
        """Full model state from the 8 measured engine states and the command histories.

        ``egr_history[i]`` is the EGR command applied ``i+1`` samples ago (``u_{k-1-i}``); only the first
        ``D_egr`` (``D_vgt``) entries are used.
        """
        x_engine = np.asarray(x_engine, dtype=float).reshape(-1)
        if x_engine.shape != (8,):
            raise DimensionError(f"x_engine must have shape (8,), got {x_engine.shape}")
        parts = [x_engine]
        if self.D_egr:
            parts.append(np.asarray(egr_history, dtype=float)[: self.D_egr])
        if self.D_vgt:
            parts.append(np.asarray(vgt_history, dtype=float)[: self.D_vgt])
        return np.concatenate(parts)

    def push(self, x: np.ndarray, u_total: np.ndarray) -> np.ndarray:
        """Shift the delay states of ``x`` by one sample with the command ``u_total`` (a copy)."""
        x = np.array(x, dtype=float)
        o = 8
        if self.D_egr:
            x[o + 1:o + self.D_egr] = x[o:o + self.D_egr - 1].copy()
            x[o] = u_total[0]
            o += self.D_egr
        if self.D_vgt:
            x[o + 1:o + self.D_vgt] = x[o:o + self.D_vgt - 1].copy()
            x[o] = u_total[1]
        return x

    def steady_target(self, s0: np.ndarray, n_e: float, w_inj: float, p_im_ref_kpa: float, chi_ref: float,
                      u_lower: np.ndarray, u_upper: np.ndarray, *, max_iter: int = 3,
                      tol: float = 1e-6) -> tuple[np.ndarray, float, int]:
        r"""Steady-state target of the set-points by a bounded Gauss-Newton iteration.

        Solves :math:`f_{gas}(z, v) = 0,\ p_{im}(z) = r_p,\ \chi_{egr}(z, v) = r_\chi` for the gas/turbo
        states :math:`z` and the actuator positions :math:`v = (u_{egr}, u_{vgt})` (actuator states at
        :math:`v`), each residual scaled to about one unit; :math:`v` is projected onto the bounds after
        every step, and a step that does not reduce the residual is halved (up to 4 times).  Warm-started
        from ``s0`` (7,).  Returns ``(s, residual_norm, iterations)``; an unreachable set-point leaves a
        residual > 0 at the nearest point found (the actuators saturated).
        """
        import casadi as ca  # noqa: F401  (the target function is a casadi Function)

        fn = self.target_function
        dd = np.array([n_e, w_inj], dtype=float)
        rr = np.array([p_im_ref_kpa, chi_ref], dtype=float)
        s = np.array(s0, dtype=float)
        s[5:] = np.clip(s[5:], u_lower, u_upper)

        buf = self.__dict__.get("_target_buf")
        if buf is None:
            ins = [np.zeros(7), np.zeros(2), np.zeros(2)]
            outs = [np.zeros(7), np.zeros((7, 7))]
            b, call = fn.buffer()
            for i, arg in enumerate(ins):
                b.set_arg(i, memoryview(arg))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
            for i, res in enumerate(outs):
                b.set_res(i, memoryview(res))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
            buf = self.__dict__["_target_buf"] = (b, call, ins, outs)
        _, call, ins, outs = buf
        ins[1][:] = dd
        ins[2][:] = rr

        def ev(sv):
            ins[0][:] = sv
            call()
            return outs[0].copy(), outs[1].T.copy()      # CasADi is column-major

        r, J = ev(s)
        nrm = float(np.linalg.norm(r))
        it = 0                                      # iterations started (returned)
        while it < max_iter:
            it += 1
            if nrm < tol or not np.isfinite(nrm):
                break
            try:
                try:                                # square and regular (the usual case): a plain solve
                    step = -np.linalg.solve(J, r)
                except np.linalg.LinAlgError:
                    step = -np.linalg.lstsq(J, r, rcond=None)[0]
                v = s[5:]
                out = ((v <= u_lower + 1e-9) & (step[5:] < 0)) | ((v >= u_upper - 1e-9) & (step[5:] > 0))
                if out.any():                       # saturated actuators: least squares over the rest
                    free = np.concatenate([np.ones(5, bool), ~out])
                    step = np.zeros(7)
                    step[free] = -np.linalg.lstsq(J[:, free], r, rcond=None)[0]
            except np.linalg.LinAlgError:
                break
            a = 1.0
            for _ in range(5):
                cand = s + a * step
                cand[5:] = np.clip(cand[5:], u_lower, u_upper)
                cand[:2] = np.maximum(cand[:2], 5e4)
                cand[4] = max(cand[4], 200.0)
                rc, Jc = ev(cand)
                nc = float(np.linalg.norm(rc))
                if np.isfinite(nc) and nc < nrm:
                    s, r, J, nrm = cand, rc, Jc, nc
                    break
                a *= 0.5
            else:
                break
        return s, nrm, it

    def model_hash(self) -> str:
        """Return a short content hash of the model's definition (for run manifests)."""
        import hashlib

        f, _ = self.model.to_casadi()
        key = f"{self.dt}|{self.n_sub}|{self.delays}|{self.feedback}|{self.tau_s}|{f.n_nodes() if hasattr(f, 'n_nodes') else ''}"
        return hashlib.sha256(key.encode()).hexdigest()[:16]


def _compile_functions(funcs: list, opt: str = "-O1") -> list | None:
    """Return ``funcs`` (single-stage CasADi functions) compiled to C once, or ``None``.

    Compiled with :func:`lmpc.engine.plant.compile_casadi`; ``None`` when code generation is off
    (``LMPC_CODEGEN=0``), no compiler is found or compilation fails (the caller keeps the interpreted
    functions).
    """
    import os
    import shutil

    from ..engine.plant import COMPILE_ERRORS, compile_casadi

    if os.environ.get("LMPC_CODEGEN", "1") == "0" or not shutil.which(os.environ.get("CC", "gcc")):
        return None
    try:
        return compile_casadi(funcs, "lmpc_airpath", opt)[0]
    except COMPILE_ERRORS:  # pragma: no cover - compiler problem
        return None


@functools.lru_cache(maxsize=1)
def _compiled_model_class():
    from ..models import CasadiModel

    class CompiledCasadiModel(CasadiModel):
        """A :class:`~lmpc.models.CasadiModel` whose single-stage functions are compiled to C once.

        The functions (``f``, ``h`` and their Jacobians) are compiled by :func:`_compile_functions` and
        mapped over the horizon.

        Compiling the one-stage Jacobian (about 10^4 instructions) takes seconds and is cached; the
        horizon-mapped, expanded function that ``CasadiModel(jit=True)`` would compile is N times larger.
        :meth:`to_casadi` still returns the symbolic functions (IPOPT differentiates them).
        """

        def __init__(self, *args, compile: bool = True, **kw) -> None:
            super().__init__(*args, jit=False, **kw)
            self._f_sym, self._h_sym = self._f, self._h
            self.compiled = False
            if compile:
                names = [f"{self.name}_{k}" for k in ("f", "h", "fjac", "hjac")]
                src = [ca_rename(fn, nm) for fn, nm in zip((self._f, self._h, self._fj, self._hj), names)]
                ext = _compile_functions(src)
                if ext is not None:
                    self._f, self._h, self._fj, self._hj = ext
                    self._cache.clear()
                    self.compiled = True

        def to_casadi(self):
            return self._f_sym, self._h_sym

        def _values(self, kind: str, N: int):
            """Return a buffered ``f`` (``kind="fv"``) or ``h`` (``"hv"``) mapped over ``N`` stages, values only."""
            key = (kind, N)
            bf = self._cache.get(key)
            if bf is None:
                from ..models import BufferedFunction

                fun = self._f if kind == "fv" else self._h
                no = self.nx if kind == "fv" else self.ny
                bf = BufferedFunction(fun if N == 1 else fun.map(N),
                                       [(N, self.nx), (N, self.nu), (N, self.nd)], [(N, no)])
                self._cache[key] = bf
            return bf

        def _evaluate(self, kind: str, X, U, D) -> np.ndarray:
            bf = self._values(kind, X.shape[0])
            ins = bf.inputs
            ins[0][...] = X
            ins[1][...] = U
            ins[2][...] = D
            return bf()[0]

        def step_values(self, X, U, D) -> np.ndarray:
            """``f(X[k], U[k], D[k])`` for all rows (no Jacobians; a view of a reused buffer)."""
            return self._evaluate("fv", X, U, D)

        def output_values(self, X, U, D) -> np.ndarray:
            """``h(X[k], U[k], D[k])`` for all rows (no Jacobians; a view of a reused buffer)."""
            return self._evaluate("hv", X, U, D)

        def rollout_values(self, x0, U, D) -> np.ndarray:
            """Return the states ``x_1 .. x_H`` of ``x_{k+1} = f(x_k, U[k], D[k])`` from ``x0``, shape ``(H, nx)``.

            One call of ``f.mapaccum(H)``, sequential in C; the result is a view of a reused buffer.
            """
            H = U.shape[0]
            key = ("roll", H)
            bf = self._cache.get(key)
            if bf is None:
                from ..models import BufferedFunction

                bf = BufferedFunction(self._f.mapaccum(f"{self.name}_roll{H}", H),
                                       [(self.nx,), (H, self.nu), (H, self.nd)], [(H, self.nx)])
                self._cache[key] = bf
            ins = bf.inputs
            ins[0][...] = x0
            ins[1][...] = U
            ins[2][...] = D
            return bf()[0]

    return CompiledCasadiModel


def ca_rename(fn, name: str):
    """``fn`` under a new name (CasADi code generation uses the function name as the C symbol)."""
    import casadi as ca

    ins = fn.sx_in()
    return ca.Function(name, ins, fn.call(ins), fn.name_in(), fn.name_out())


def CompiledCasadiModel(*args, **kw):  # noqa: N802 - a factory that looks like the class
    """Build the compiled CasADi model class lazily (``casadi`` imported on first use)."""
    return _compiled_model_class()(*args, **kw)


def build_airpath_model(params: Any = None, *, dt: float = 0.02, n_sub: int = 4, delays: str = "states",
                        feedback: bool = False, jit: bool = True, n_fixed_point: int | None = None,
                        name: str | None = None) -> AirpathModel:
    """Build the discrete airpath prediction model (formulation in the module docstring).

    Parameters
    ----------
    params : EngineParams, optional
        Engine parameters (default: the plant's).
    dt : float
        Sample time [s] (default 0.02).
    n_sub : int
        RK4 sub-steps per sample (default 4: 5 ms, the plant's step).
    delays : {"states", "none"}
        Transport delays as delay states, or left out.
    feedback : bool
        Build the feedback form (input = correction, ``u_ff`` as disturbance).
    jit : bool
        Compile the batched Jacobian functions to C (CasADi JIT), see :class:`lmpc.models.CasadiModel`.
    n_fixed_point : int, optional
        Fixed-point iterations of the cylinder-temperature loop in the prediction model (default: the
        plant's, ``params.n_fixed_point``).  Fewer iterations give a cheaper model with a small error.
    """
    import casadi as ca

    from ..engine.model import casadi_ops, engine_rhs
    from ..engine.params import DEFAULT_PARAMS
    p = DEFAULT_PARAMS if params is None else params
    if n_fixed_point is not None:
        p = replace(p, n_fixed_point=int(n_fixed_point))
    if delays not in DELAY_MODES:
        raise ConfigurationError(f"delays must be one of {DELAY_MODES}, got {delays!r}")
    if not (isinstance(n_sub, int) and n_sub >= 1):
        raise ConfigurationError(f"n_sub must be an integer >= 1, got {n_sub!r}")
    if not (np.isfinite(dt) and dt > 0):
        raise ConfigurationError(f"dt must be > 0, got {dt!r}")
    if delays == "states" and p.actuator_dynamics:
        tau_e, tau_v = float(p.tau_degr), float(p.tau_dvgt)
    else:
        tau_e = tau_v = 0.0
    De, me = delay_schedule(tau_e, dt, n_sub)
    Dv, mv = delay_schedule(tau_v, dt, n_sub)
    nx = 8 + De + Dv
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", 2)
    nd = 4 if feedback else 2
    d = ca.SX.sym("d", nd)
    n_e, w_inj = d[0], d[1]
    u_tot = u + d[2:4] if feedback else u
    hist_e = [x[8 + i] for i in range(De)]            # u_{k-1-i}
    hist_v = [x[8 + De + i] for i in range(Dv)]

    def cmd(hist, w, j, cur):
        return sum(wt * (cur if m == 0 else hist[-m - 1]) for m, wt in sorted(w[j].items()))

    ops = casadi_ops()
    xs, us = ca.SX.sym("xs", 8), ca.SX.sym("us", 4)
    xd, out = engine_rhs(xs, us, p, ops)
    frhs = ca.Function("rhs", [xs, us], [ca.densify(xd)])
    hy = ca.Function("hy", [xs, us], [ca.densify(ca.vertcat(out["p_im_kpa"], out["chi_egr"]))])
    h = dt / n_sub
    xe = x[:8]
    for j in range(n_sub):
        ue_j = cmd(hist_e, me, j, u_tot[0])
        uv_j = cmd(hist_v, mv, j, u_tot[1])
        uj = ca.vertcat(w_inj, ue_j, uv_j, n_e)
        k1 = frhs(xe, uj)
        k2 = frhs(xe + h / 2 * k1, uj)
        k3 = frhs(xe + h / 2 * k2, uj)
        k4 = frhs(xe + h * k3, uj)
        xe = xe + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    parts = [xe]
    if De:
        parts.append(ca.vertcat(u_tot[0], *hist_e[:-1]) if De > 1 else u_tot[0])
    if Dv:
        parts.append(ca.vertcat(u_tot[1], *hist_v[:-1]) if Dv > 1 else u_tot[1])
    fnext = ca.vertcat(*parts)
    # outputs depend on the state only (chi_egr and p_im are functions of the gas and actuator states)
    y = hy(x[:8], ca.vertcat(w_inj, 0.0, 20.0, n_e))
    from ..engine.model import STATE_NAMES

    specs = [SignalSpec(nm, un, nom) for nm, un, nom in zip(STATE_NAMES, ("Pa", "Pa", "-", "-", "rad/s", "%", "%", "%"),
                                                           ENGINE_STATE_NOMINALS)]
    specs += [SignalSpec(f"u_egr_m{i + 1}", "%", 50.0) for i in range(De)]
    specs += [SignalSpec(f"u_vgt_m{i + 1}", "%", 50.0) for i in range(Dv)]
    in_specs = ((SignalSpec("du_egr_fb", "%", 10.0), SignalSpec("du_vgt_fb", "%", 10.0)) if feedback else
                (SignalSpec("u_egr", "%", 50.0), SignalSpec("u_vgt", "%", 50.0)))
    d_specs = [SignalSpec("n_e", "rpm", 1500.0), SignalSpec("w_inj", "mg/stroke", 100.0)]
    if feedback:
        d_specs += [SignalSpec("u_egr_ff", "%", 50.0), SignalSpec("u_vgt_ff", "%", 50.0)]
    out_specs = (SignalSpec("p_im_kpa", "kPa", 150.0), SignalSpec("chi_egr", "-", 0.1))
    # steady-state target residual: unknowns s = [p_im, p_em, X_Oim, X_Oem, omega_t, u_egr, u_vgt]
    sv = ca.SX.sym("s", 7)
    dd = ca.SX.sym("dd", 2)
    rr = ca.SX.sym("r", 2)
    xs_ss = ca.vertcat(sv[:5], sv[5], sv[5], sv[6])
    us_ss = ca.vertcat(dd[1], sv[5], sv[6], dd[0])
    xd_ss, out_ss = engine_rhs(xs_ss, us_ss, p, ops)
    scale = ca.DM([1e-5 * 0.02, 1e-5 * 0.02, 0.2, 0.2, 1e-3 * 0.2])    # ~ per-second time constants
    res = ca.vertcat(xd_ss[:5] * scale, (out_ss["p_im_kpa"] - rr[0]) / 10.0, (out_ss["chi_egr"] - rr[1]) / 0.02)
    target_fn = ca.Function("airpath_target", [sv, dd, rr], [ca.densify(res), ca.densify(ca.jacobian(res, sv))])
    mdl = CompiledCasadiModel(x, u, fnext, d, y, state_specs=specs, input_specs=in_specs, disturbance_specs=d_specs,
                              output_specs=out_specs, name=name or ("airpath_fb" if feedback else "airpath_ff"),
                              compile=jit)
    if jit:
        ext = _compile_functions([ca_rename(target_fn, f"{mdl.name}_target")])
        if ext is not None:
            target_fn = ext[0]
    return AirpathModel(model=mdl, dt=float(dt), n_sub=n_sub, delays=delays, D_egr=De, D_vgt=Dv,
                        feedback=bool(feedback), tau_s=(tau_e, tau_v), schedule={"egr": me, "vgt": mv},
                        target_function=target_fn)
