r"""The IPOPT reference: full nonlinear MPC of an :class:`~lmpc.ocp.OCP` through CasADi.

The OCP is transcribed by multiple shooting with exact derivatives into the NLP

.. math::

    \min_{z}\ J(z;p) \quad\text{s.t.}\quad x_0 = \hat x_0,\quad
    x_{k+1} = f(x_k, u_k, d_k) + b,\quad \underline u_k \le u_k \le \overline u_k,\quad \text{rate, affine,
    soft and epigraph rows},

with the same variables as the sparse QP (states, inputs, slacks :math:`\varepsilon`, epigraph variables
:math:`t`; same :class:`~lmpc.qp.layout.QPLayout` order) and the same costs and constraints as
:mod:`lmpc.qp.transcription`, but with the nonlinear model and outputs :math:`y_k = h(x_k, u_k, d_k)`
instead of their linearization.  1-norm terms use the same LP epigraph form :math:`-t \le e \le t`
(exact, no smoothing).  :math:`b = 0` in the positional form and :math:`b = \hat x_0 - f(x_{-1},
u_{-1}, d_{-1})` in the velocity form (see :mod:`lmpc.ocp`).

The NLP is built once; every :meth:`NMPC.solve` passes the parameter values (measured state, previous
input, disturbances, references) and bounds, and is warm-started from the previous solution shifted by one
step (primal) and, with ``warm_start_dual=True``, from the previous multipliers.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import ConfigurationError, SolverNotFound
from .mpc import RecedingHorizon
from .ocp import OCP, OCPSolution
from .qp.layout import QPLayout
from .status import SolveStatus

__all__ = ["NMPC", "ipopt_status"]

_IPOPT_STATUS = {
    "Solve_Succeeded": "optimal",
    "Solved_To_Acceptable_Level": "inaccurate",
    "Feasible_Point_Found": "inaccurate",
    "Infeasible_Problem_Detected": "infeasible",
    "Diverging_Iterates": "numerical_error",
    "User_Requested_Stop": "numerical_error",
    "Maximum_Iterations_Exceeded": "max_iterations",
    "Maximum_CpuTime_Exceeded": "time_limit",
    "Maximum_WallTime_Exceeded": "time_limit",
    "Restoration_Failed": "numerical_error",
    "Error_In_Step_Computation": "numerical_error",
    "Search_Direction_Becomes_Too_Small": "inaccurate",
    "Not_Enough_Degrees_Of_Freedom": "infeasible",
    "Invalid_Number_Detected": "numerical_error",
}


def ipopt_status(return_status: str):
    """Map an IPOPT ``return_status`` string to :class:`~lmpc.qp.problem.SolveStatus`."""
    return SolveStatus(_IPOPT_STATUS.get(str(return_status), "numerical_error"))


class NMPC(RecedingHorizon):
    r"""IPOPT nonlinear MPC of an OCP (formulation in the module docstring).

    Two ways to use it: :meth:`solve` (one NLP for given parameter values) and, as a controller with the
    interface of :class:`lmpc.LinearizedMPC`, :meth:`reset` / :meth:`step` / :attr:`plan` /
    :meth:`qp_layout` (the measurement, reference and fallback rules of :mod:`lmpc.mpc`).

    Parameters
    ----------
    ocp : OCP
    tol : float
        IPOPT ``tol`` (and ``acceptable_tol`` = 100 tol).
    max_iter : int
    max_cpu_time, max_wall_time : float, optional
        Limits in seconds (IPOPT ``max_cpu_time``, ``max_wall_time``); hitting one gives status ``time_limit``.
    warm_start : bool
        Start from the previous solution shifted by one step.
    warm_start_dual : bool
        Also pass the previous multipliers (``warm_start_init_point``).
    print_level : int
    options : dict, optional
        Extra IPOPT options (``{"mu_strategy": "adaptive", ...}``).
    fallback : {"shift", "hold", "raise"}
        What :meth:`step` applies when IPOPT fails (see :mod:`lmpc.status`).
    accept_inaccurate : bool
        :meth:`step` applies a solution of status ``inaccurate`` (IPOPT's acceptable level).
    """

    def __init__(self, ocp: OCP, *, tol: float = 1e-8, max_iter: int = 500, max_cpu_time: float | None = None,
                 max_wall_time: float | None = None, warm_start: bool = True, warm_start_dual: bool = False,
                 print_level: int = 0, options: Mapping[str, Any] | None = None, fallback: str = "shift",
                 accept_inaccurate: bool = True) -> None:
        if not isinstance(ocp, OCP):
            raise ConfigurationError(f"ocp must be an OCP, got {type(ocp).__name__}")
        if not (tol > 0):
            raise ConfigurationError(f"tol must be > 0, got {tol!r}")
        if not (isinstance(max_iter, int) and max_iter >= 1):
            raise ConfigurationError(f"max_iter must be an integer >= 1, got {max_iter!r}")
        try:
            import casadi  # noqa: F401
        except ImportError as e:  # pragma: no cover - casadi is a core dependency
            raise SolverNotFound("the IPOPT reference needs casadi: pip install casadi") from e
        self.ocp = ocp
        self.warm_start = bool(warm_start)
        self.warm_start_dual = bool(warm_start_dual)
        ipopt = {"tol": float(tol), "acceptable_tol": 100 * float(tol), "max_iter": int(max_iter),
                 "print_level": int(print_level), "sb": "yes"}
        if max_cpu_time is not None:
            ipopt["max_cpu_time"] = float(max_cpu_time)
        if max_wall_time is not None:
            ipopt["max_wall_time"] = float(max_wall_time)
        if warm_start_dual:
            ipopt.update({"warm_start_init_point": "yes", "warm_start_bound_push": 1e-8,
                          "warm_start_mult_bound_push": 1e-8, "mu_init": 1e-5})
        ipopt.update(dict(options or {}))
        self.ipopt_options = ipopt
        self.accept_inaccurate = bool(accept_inaccurate)
        self.label = "NMPC(ipopt)"
        self._build()
        self._prev: dict[str, np.ndarray] | None = None
        self._init_core(fallback)

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        import casadi as ca

        ocp = self.ocp
        N, nx, nu, nd, ny = ocp.N, ocp.nx, ocp.nu, ocp.nd, ocp.ny
        f, h = ocp.model.to_casadi()
        L = QPLayout()
        L.add_variables("x", (N + 1, nx))
        L.add_variables("u", (N, nu))
        for t in ocp.terms:
            if t.kind == "soft":
                L.add_variables(f"slack:{t.name}", (t.expr.steps.size, t.expr.m))
            elif t.kind == "l1":
                L.add_variables(f"epi:{t.name}", (t.expr.steps.size, t.expr.m))
        self.layout = L
        Sym: Any
        try:
            Sym = ca.SX
            z = Sym.sym("z", L.n)
            f(Sym.sym("x", nx), Sym.sym("u", nu), Sym.sym("d", nd))
        except Exception:  # a model written with MX
            Sym = ca.MX
            z = Sym.sym("z", L.n)

        def block(name):
            b = L.variables[name]
            return [z[b.start + i * b.shape[1]: b.start + (i + 1) * b.shape[1]] for i in range(b.shape[0])]

        X, U = block("x"), block("u")
        # parameters: x0, x_prev, u_prev, d (N, nd), d_prev, quadratic-term constants
        pblocks: dict[str, tuple[int, tuple[int, ...]]] = {}
        sizes = [("x0", (nx,)), ("x_prev", (nx,)), ("u_prev", (nu,)), ("d", (N, nd)), ("d_prev", (nd,))]
        for t in ocp.terms:
            if t.kind in ("quadratic", "linear"):
                sizes.append((f"const:{t.name}", (t.expr.steps.size, t.expr.m)))
        off = 0
        for name, shp in sizes:
            pblocks[name] = (off, shp)
            off += int(np.prod(shp))
        p = Sym.sym("p", off)
        self._pblocks, self._np = pblocks, off

        def pvec(name, i=None):
            o, shp = pblocks[name]
            if len(shp) == 1:
                return p[o:o + shp[0]]
            return p[o + i * shp[1]: o + (i + 1) * shp[1]]

        Dk = [pvec("d", k) for k in range(N)]
        idx = lambda k: min(k, N - 1)  # noqa: E731
        Ysym = [h(X[k], U[idx(k)], Dk[idx(k)]) for k in range(N + 1)] if ny else [Sym.zeros(0, 1)] * (N + 1)

        g: list[Any] = []
        lbg_fixed: list[np.ndarray] = []
        ubg_fixed: list[np.ndarray] = []
        gblocks: dict[str, tuple[int, int]] = {}

        def add_rows(name, exprs, lb, ub):
            start = sum(int(e.numel()) for e in g)
            for e in exprs:
                g.append(e)
            n = sum(int(e.numel()) for e in exprs)
            gblocks[name] = (start, n)
            lbg_fixed.append(np.broadcast_to(lb, (n,)).astype(float))
            ubg_fixed.append(np.broadcast_to(ub, (n,)).astype(float))

        add_rows("x0", [X[0] - pvec("x0")], 0.0, 0.0)
        if ocp.form == "velocity":
            bias = pvec("x0") - f(pvec("x_prev"), pvec("u_prev"), pvec("d_prev"))
        else:
            bias = 0
        def stage_map(k):      # f applied m_k times, input and disturbance held (OCP.stage_steps)
            xk = X[k]
            for _ in range(int(ocp.stage_steps[k])):
                xk = f(xk, U[k], Dk[k]) + bias
            return xk

        add_rows("dynamics", [X[k + 1] - stage_map(k) for k in range(N)], 0.0, 0.0)
        if ocp.rate_lower is not None:
            add_rows("du_bounds", [U[0] - pvec("u_prev")] + [U[k] - U[k - 1] for k in range(1, N)], 0.0, 0.0)

        def expr_val(t, k):
            ex = t.expr
            e = ca.mtimes(ca.DM(ex.Gx), X[k]) + ca.mtimes(ca.DM(ex.Gu), U[idx(k)])
            if ny and ex.uses_y:
                e = e + ca.mtimes(ca.DM(ex.Gy), Ysym[k])
            return e

        J: Any = 0
        for t in ocp.terms:
            ex = t.expr
            S = ex.steps
            if t.kind == "quadratic":
                Ws = t.step_weight()
                for i, k in enumerate(S):
                    e = expr_val(t, k) + pvec(f"const:{t.name}", i)
                    J += ca.bilin(ca.DM(Ws[i]), e, e)
            elif t.kind == "linear":
                for k in S:
                    J += ca.sum1(expr_val(t, k))
            elif t.kind == "bound":
                add_rows(f"bound:{t.name}", [expr_val(t, k) for k in S], 0.0, 0.0)
            elif t.kind == "soft":
                E = block(f"slack:{t.name}")
                if np.any(t.linear):
                    zs = t.step_weight("linear")
                    J += sum((ca.dot(ca.DM(zs[i]), E[i]) for i in range(S.size)), ca.DM(0))
                if np.any(t.quadratic):
                    rs = t.step_weight("quadratic")
                    J += sum((ca.dot(ca.DM(rs[i]), E[i] ** 2) for i in range(S.size)), ca.DM(0))
                add_rows(f"soft_lo:{t.name}", [expr_val(t, k) + E[i] for i, k in enumerate(S)], 0.0, 0.0)
                add_rows(f"soft_hi:{t.name}", [expr_val(t, k) - E[i] for i, k in enumerate(S)], 0.0, 0.0)
            elif t.kind == "l1":
                T = block(f"epi:{t.name}")
                ws = t.step_weight()
                J += sum((ca.dot(ca.DM(ws[i]), T[i]) for i in range(S.size)), ca.DM(0))
                add_rows(f"l1_pos:{t.name}", [expr_val(t, k) - T[i] for i, k in enumerate(S)], 0.0, 0.0)
                add_rows(f"l1_neg:{t.name}", [expr_val(t, k) + T[i] for i, k in enumerate(S)], 0.0, 0.0)
        if ocp.R is not None:
            Rm = ca.DM(ocp.R)
            du = [U[0] - pvec("u_prev")] + [U[k] - U[k - 1] for k in range(1, N)]
            J += sum(ca.bilin(Rm, e, e) for e in du)
        self._gblocks = gblocks
        self._lbg0 = np.concatenate(lbg_fixed) if lbg_fixed else np.zeros(0)
        self._ubg0 = np.concatenate(ubg_fixed) if ubg_fixed else np.zeros(0)
        nlp = {"x": z, "p": p, "f": J, "g": ca.vertcat(*g) if g else Sym.zeros(0, 1)}
        opts: dict[str, Any] = {"ipopt": self.ipopt_options, "print_time": False, "error_on_fail": False}
        try:
            self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        except RuntimeError as exc:   # e.g. "No such IPOPT option: bogus" -- a bad setting, not a solver failure
            msg = str(exc).strip().splitlines()[-1].split(": ", 1)[-1] if str(exc).strip() else repr(exc)
            raise ConfigurationError(f"IPOPT options {sorted(self.ipopt_options)}: {msg}") from None

    # ------------------------------------------------------------------ solve
    def reset(self, x0: Any = None, u_prev: Any = None) -> None:
        """Forget the previous solution (the next solve starts cold) and the plan.

        ``x0``/``u_prev`` as in :meth:`lmpc.LinearizedMPC.reset`.
        """
        super().reset(x0, u_prev)
        self._prev = None

    def _restart_solver(self) -> None:
        """After :meth:`resync`: the next solve starts from the plan, not from the previous NLP solution."""
        self._prev = None

    def qp_layout(self) -> QPLayout:
        """Return the layout of the NLP's variables (the same blocks and order as the sparse QP's)."""
        return self.layout

    def _solve(self, params, timings):
        """Solve the NLP of one :meth:`step`.

        Warm-started from the previous solution, or cold from the rollout of the held input.
        """
        guess = None
        if self._prev is None or not self.warm_start:
            t0 = time.perf_counter()
            guess = self._expansion(params)
            timings["linearize"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        sol = self.solve(params, guess=guess)
        timings["solve"] += time.perf_counter() - t0
        if sol.x is None:
            return sol.status, sol.iterations, None, None, None, {"return_status": sol.extras.get("return_status")}
        return sol.status, sol.iterations, sol.x, sol.u, sol, {"return_status": sol.extras.get("return_status")}

    def _bounds(self, params, values, rt):
        ocp, L = self.ocp, self.layout
        lbx, ubx = np.full(L.n, -np.inf), np.full(L.n, np.inf)
        bu = L.variables["u"]
        lbx[bu.slice], ubx[bu.slice] = values["u_lower"].ravel(), values["u_upper"].ravel()
        lbg, ubg = self._lbg0.copy(), self._ubg0.copy()

        def rows(name):
            s, n = self._gblocks[name]
            return slice(s, s + n)

        if "du_lower" in values:
            lbg[rows("du_bounds")], ubg[rows("du_bounds")] = values["du_lower"].ravel(), values["du_upper"].ravel()
        for t in ocp.terms:
            v = values["terms"][t.name]
            g = v["const"]
            if t.kind == "bound":
                lbg[rows(f"bound:{t.name}")] = (v["lower"] - g).ravel()
                ubg[rows(f"bound:{t.name}")] = (v["upper"] - g).ravel()
            elif t.kind == "soft":
                lbg[rows(f"soft_lo:{t.name}")] = (v["lower"] - g).ravel()
                ubg[rows(f"soft_lo:{t.name}")] = np.inf
                lbg[rows(f"soft_hi:{t.name}")] = -np.inf
                ubg[rows(f"soft_hi:{t.name}")] = (v["upper"] - g).ravel()
                b = L.variables[f"slack:{t.name}"]
                lbx[b.slice] = 0.0
            elif t.kind == "l1":
                lbg[rows(f"l1_pos:{t.name}")] = -np.inf
                ubg[rows(f"l1_pos:{t.name}")] = (-g).ravel()
                lbg[rows(f"l1_neg:{t.name}")] = (-g).ravel()
                ubg[rows(f"l1_neg:{t.name}")] = np.inf
        return lbx, ubx, lbg, ubg

    def _pvalues(self, rt, values) -> np.ndarray:
        p = np.zeros(self._np)

        def put(name, v):
            o, shp = self._pblocks[name]
            p[o:o + int(np.prod(shp))] = np.asarray(v, dtype=float).ravel()

        put("x0", rt["x0"])
        put("x_prev", rt.get("x_prev", rt["x0"]))
        put("u_prev", rt["u_prev"])
        put("d", rt["D"])
        put("d_prev", rt.get("d_prev", rt["D"][0] if self.ocp.nd else np.zeros(0)))
        for t in self.ocp.terms:
            if t.kind in ("quadratic", "linear"):
                put(f"const:{t.name}", values["terms"][t.name]["const"])
        return p

    def initial_guess(self, params, X=None, U=None) -> np.ndarray:
        """Return a primal vector from trajectories (defaults: ``x0`` held, inputs at ``u_prev`` clipped to bounds)."""
        ocp, L = self.ocp, self.layout
        rt = ocp.runtime(params)
        values = ocp.resolve(params)
        if U is None:
            U = np.clip(np.broadcast_to(rt["u_prev"], (ocp.N, ocp.nu)), values["u_lower"], values["u_upper"])
        if X is None:
            X = np.broadcast_to(rt["x0"], (ocp.N + 1, ocp.nx))
        z = np.zeros(L.n)
        z[L.variables["x"].slice] = np.asarray(X, dtype=float).ravel()
        z[L.variables["u"].slice] = np.asarray(U, dtype=float).ravel()
        Y = ocp.outputs(np.asarray(X, float).reshape(ocp.N + 1, ocp.nx), np.asarray(U, float).reshape(ocp.N, ocp.nu),
                        rt["D"])
        for t in ocp.terms:
            if t.kind in ("soft", "l1"):
                e = ocp.expression_values(t, np.asarray(X, float).reshape(ocp.N + 1, ocp.nx),
                                          np.asarray(U, float).reshape(ocp.N, ocp.nu), Y, values)
                v = values["terms"][t.name]
                if t.kind == "l1":
                    z[L.variables[f"epi:{t.name}"].slice] = np.abs(e).ravel()
                else:
                    z[L.variables[f"slack:{t.name}"].slice] = np.maximum(
                        0.0, np.maximum(v["lower"] - e, e - v["upper"])).ravel()
        return z

    def solve(self, params: Mapping[str, Any], guess: Any = None) -> OCPSolution:
        """Solve for the parameter values ``params`` (same keys as the QP transcription).

        ``guess`` is an :class:`~lmpc.ocp.OCPSolution`, an ``(X, U)`` tuple or a full primal vector; without
        it the previous solution shifted by one step is used (or a cold start).
        """
        ocp, L = self.ocp, self.layout
        rt = ocp.runtime(params)
        values = ocp.resolve(params)
        lbx, ubx, lbg, ubg = self._bounds(params, values, rt)
        pv = self._pvalues(rt, values)
        args: dict[str, Any] = {"p": pv, "lbx": lbx, "ubx": ubx, "lbg": lbg, "ubg": ubg}
        if guess is not None:
            if isinstance(guess, OCPSolution):
                z0 = self.initial_guess(params, guess.x, guess.u)
            elif isinstance(guess, tuple):
                z0 = self.initial_guess(params, *guess)
            else:
                z0 = np.asarray(guess, dtype=float)
        elif self.warm_start and self._prev is not None:
            z0 = self._shifted(self._prev["x"], rt["x0"])
            if self.warm_start_dual:
                args["lam_g0"] = self._prev["lam_g"]
                args["lam_x0"] = self._prev["lam_x"]
        else:
            z0 = self.initial_guess(params)
        args["x0"] = np.clip(z0, lbx, ubx)
        t0 = time.perf_counter()
        res = self.solver(**args)
        wall = time.perf_counter() - t0
        stats = self.solver.stats()
        status = ipopt_status(stats.get("return_status", ""))
        zopt = np.asarray(res["x"]).ravel()
        out = OCPSolution(status=status, objective=float(res["f"]), iterations=int(stats.get("iter_count", 0)),
                          solve_time=wall, backend="ipopt",
                          extras={"return_status": stats.get("return_status"), "z": zopt,
                                  "t_wall_ipopt": stats.get("t_wall_total", np.nan)})
        if status.value in ("optimal", "inaccurate") and np.all(np.isfinite(zopt)):
            out.x = L.var("x", zopt).copy()
            out.u = L.var("u", zopt).copy()
            for name in L.variables:
                if name.startswith("slack:"):
                    out.slacks[name[6:]] = L.var(name, zopt).copy()
                elif name.startswith("epi:"):
                    out.epigraph[name[4:]] = L.var(name, zopt).copy()
            self._prev = {"x": zopt, "lam_g": np.asarray(res["lam_g"]).ravel(), "lam_x": np.asarray(res["lam_x"]).ravel()}
        return out

    def _shifted(self, z: np.ndarray, x0: np.ndarray) -> np.ndarray:
        L = self.layout
        z = z.copy()
        for b in L.variables.values():
            blk = z[b.slice].reshape(b.shape)
            if blk.shape[0] > 1:
                blk[:-1] = blk[1:].copy()
        z[L.variables["x"].slice][: self.ocp.nx] = x0
        return z
