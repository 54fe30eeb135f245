"""acados side of ``lmpc bench peers``: build the exported OCP with acados_template, replay the samples.

Run in the acados environment (``bench/peers/make_envs.sh``): ``python acados_driver.py --problem P.npz``.
Prints one JSON line: per variant (SQP_RTI, SQP; HPIPM with partial condensing, Gauss-Newton, the options of
``DEFAULT_OPTIONS``) the step times, acados' own ``time_tot``, the iterations and the first moves.  A step is
what a C program calling the generated solver does (``acados_step.c``, one ctypes call): set ``x0``, the stage
parameters and the input bounds that changed, solve, read ``u_0``.  ``--io template`` runs the same step
through acados_template's Python setters instead (the same moves; ~1 ms more per EMPC step).

How the OCP is written (see ``common.py`` for the data):

* state ``xa = [x / x_nominal; u_prev]`` (states scaled by their nominal magnitudes; the previous input as a state: ``u_prev+ = u``), input ``u``, stage parameter
  ``p = [d; m; term data]``; dynamics ``DISCRETE``: ``xa+ = [f(x, u, d); u]``.  A non-uniform grid
  (``OCP.stage_steps``, move blocking) is written on the model-step grid with the input held inside a stage
  (``common.expand_grid``: rate bounds 0 there), since this acados has one model for all stages;
* quadratic terms and the rate penalty: ``NONLINEAR_LS`` residuals ``L (G z + g)`` with ``W = 2 I`` on the
  stage's active rows (acados' cost is ``0.5 |r|_W^2``);
* 1-norms ``w |e|``: soft nonlinear constraints ``0 <= e <= 0`` (``idxsh``) with linear slack weights
  ``zl = zu = w`` and ``Zl = Zu = 0`` -- the slacks are the epigraph of the 1-norm;
* soft bounds (the soot limit): ``e - upper <= 0`` soft, ``zu`` = the linear penalty, ``Zu`` = 2 x the
  quadratic one;
* input bounds: ``lbu``/``ubu``; rate bounds: hard nonlinear constraints on ``u - u_prev``;
* the initial state ``xa_0 = [x0; u_prev]`` via ``lbx_0 = ubx_0``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from common import (  # noqa: E402
    BIG,
    check_functions,
    decode_function,
    emit,
    expand_grid,
    load_problem,
    percentiles,
    pin_cpu,
    psd_sqrt,
)


def _acados_env() -> None:
    """``ACADOS_SOURCE_DIR`` as acados_template expects it, from the comma-deps-acados wheel's folders."""
    import acados

    root = os.path.join(os.path.dirname(acados.__file__), "_source_dir")
    inst = os.path.join(os.path.dirname(acados.__file__), "install")
    if not os.path.isdir(root):
        os.makedirs(os.path.join(root, "interfaces", "acados_template"), exist_ok=True)
        for d in ("include", "lib", "bin", "cmake"):
            if not os.path.exists(os.path.join(root, d)):
                os.symlink(os.path.join(inst, d), os.path.join(root, d))
        link = os.path.join(root, "interfaces", "acados_template", "acados_template")
        if not os.path.exists(link):
            os.symlink(acados.TEMPLATE_DIR, link)
    os.environ["ACADOS_SOURCE_DIR"] = root
    sys.path.insert(0, os.path.dirname(acados.TEMPLATE_DIR))     # acados_template is a folder of the wheel
    lib = os.path.join(root, "lib")
    if lib not in os.environ.get("LD_LIBRARY_PATH", ""):
        # the dynamic loader reads LD_LIBRARY_PATH at start-up: re-exec once with it set
        os.environ["LD_LIBRARY_PATH"] = lib + ":" + os.environ.get("LD_LIBRARY_PATH", "")
        os.execv(sys.executable, [sys.executable] + sys.argv)


class Layout:
    """Rows of the LS residual and of the nonlinear constraints at a stage, and the parameter vector."""

    def __init__(self, spec: dict, data: dict):
        self.spec, self.data = spec, data
        N, nd = spec["N"], spec["nd"]
        self.np = nd + 1
        self.poff: dict[str, int] = {}
        for t in spec["terms"]:
            self.poff[t["name"]] = self.np
            self.np += t["m"] * (3 if t["kind"] in ("bound", "soft") else 1)
        if spec["rate_bounds"]:
            self.poff["__rate"] = self.np
            self.np += 2 * spec["nu"]
        self.N = N

    def params(self, s: int) -> np.ndarray:
        """(N+1, np) stage parameters of sample ``s``."""
        spec, d, N = self.spec, self.data, self.N
        nd, nu = spec["nd"], spec["nu"]
        P = np.zeros((N + 1, self.np))
        D = d["D"][s]
        P[:N, :nd] = D
        P[N, :nd] = D[N - 1]
        P[:N, nd] = spec["stage_steps"]
        P[N, nd] = 1
        for t in spec["terms"]:
            o, m = self.poff[t["name"]], t["m"]
            c = d[f"{t['name']}.const"][s]
            for i, k in enumerate(t["steps"]):
                P[k, o:o + m] = c[i]
                if t["kind"] in ("bound", "soft"):
                    P[k, o + m:o + 2 * m] = np.maximum(d[f"{t['name']}.lower"][s][i], -BIG)
                    P[k, o + 2 * m:o + 3 * m] = np.minimum(d[f"{t['name']}.upper"][s][i], BIG)
            if t["kind"] in ("bound", "soft"):          # inactive stages: no bound
                act = np.zeros(N + 1, bool)
                act[t["steps"]] = True
                P[~act, o + m:o + 2 * m] = -BIG
                P[~act, o + 2 * m:o + 3 * m] = BIG
        if spec["rate_bounds"]:
            o = self.poff["__rate"]
            P[:N, o:o + nu] = np.maximum(d["du_lower"][s], -BIG)
            P[:N, o + nu:o + 2 * nu] = np.minimum(d["du_upper"][s], BIG)
            P[N, o:o + nu], P[N, o + nu:o + 2 * nu] = -BIG, BIG
        return P


# acados' best configuration per variant on these OCPs, chosen by an interleaved replay of both problems
# (docs/peers.md, "acados's configuration"): HPIPM's SPEED_ABS mode stops the RTI's QP at its absolute tolerance
# in ~5 iterations (the default BALANCE took 45-100 on the EMPC OCP for first moves within 5e-5 of each
# other), and condensing the horizon into one stage (qp_solver_cond_N = 1) is faster for these small horizons.
# SQP keeps BALANCE: with SPEED_ABS its convergence test never passes (50 iterations on every step).
DEFAULT_OPTIONS: dict[str, dict] = {
    "SQP_RTI": {"hpipm_mode": "SPEED_ABS", "qp_solver_cond_N": 1},
    "SQP": {"qp_solver_cond_N": 1},
}


def build(prob: dict, nlp: str, work: str, name: str, options: dict | None = None):
    import casadi as ca
    from acados_template import AcadosModel, AcadosOcp, AcadosOcpSolver

    spec, data = prob["spec"], prob["data"]
    N, nx, nu, nd = spec["N"], spec["nx"], spec["nu"], spec["nd"]
    f, h = decode_function(spec["f"], "f"), decode_function(spec["h"], "h")
    lay = Layout(spec, data)
    # states scaled by their nominal magnitudes (HPIPM does not scale; the airpath's pressures are ~1e5 Pa)
    sx = np.asarray(spec.get("x_nominal") or np.ones(nx), dtype=float)
    xs = ca.SX.sym("xs", nx)
    x = xs * ca.DM(sx)
    up = ca.SX.sym("up", nu)
    u = ca.SX.sym("u", nu)
    p = ca.SX.sym("p", lay.np)
    d = p[:nd]
    steps = spec["stage_steps"]
    xn = f(x, u, d)
    if any(s != 1 for s in steps):
        raise NotImplementedError("a non-uniform grid must be expanded first (common.expand_grid)")
    model = AcadosModel()
    model.name = name
    model.x = ca.vertcat(xs, up)
    model.u = u
    model.p = p
    model.disc_dyn_expr = ca.vertcat(xn / ca.DM(sx), u)

    def rows(term_filter, uu):
        """LS residual and constraint rows for the terms passing ``term_filter``, with input ``uu``."""
        y = h(x, uu, d)
        res, wrow, con, kinds = [], [], [], []
        for t in spec["terms"]:
            if not term_filter(t):
                continue
            o, mm = lay.poff[t["name"]], t["m"]
            e = ca.mtimes(ca.DM(t["Gx"]), x) + ca.mtimes(ca.DM(t["Gu"]), uu) + p[o:o + mm]
            if np.any(t["Gy"] != 0):
                e = e + ca.mtimes(ca.DM(t["Gy"]), y)
            if t["kind"] == "quadratic":
                res.append(ca.mtimes(ca.DM(psd_sqrt(t["weight"])), e))
                wrow += [t["name"]] * mm
            elif t["kind"] == "l1":
                con.append(e)
                kinds += [("l1", t, i) for i in range(mm)]
            elif t["kind"] in ("bound", "soft"):
                lo, hi = p[o + mm:o + 2 * mm], p[o + 2 * mm:o + 3 * mm]
                for i in range(mm):
                    if np.any(np.isfinite(data[f"{t['name']}.upper"][:, :, i])):
                        con.append(e[i] - hi[i])
                        kinds.append((t["kind"] + "_hi", t, i))
                    if np.any(np.isfinite(data[f"{t['name']}.lower"][:, :, i])):
                        con.append(lo[i] - e[i])
                        kinds.append((t["kind"] + "_lo", t, i))
            else:
                raise NotImplementedError(f"term kind {t['kind']!r} ({t['name']}) is not written for acados")
        return res, wrow, con, kinds

    stage_terms = lambda t: any(k < N for k in t["steps"])       # noqa: E731
    term_terms = lambda t: N in t["steps"]                       # noqa: E731
    res, wrow, con, kinds = rows(stage_terms, u)
    if spec["R"] is not None:
        res.append(ca.mtimes(ca.DM(psd_sqrt(spec["R"])), u - up))
        wrow += ["__R"] * nu
    if spec["rate_bounds"]:
        o = lay.poff["__rate"]
        for i in range(nu):
            con.append((u - up)[i] - p[o + nu + i])
            kinds.append(("rate_hi", None, i))
            con.append(p[o + i] - (u - up)[i])
            kinds.append(("rate_lo", None, i))
    res_e, wrow_e, con_e, kinds_e = rows(term_terms, up)          # u_N := u_{N-1}
    ocp = AcadosOcp()
    ocp.model = model
    ocp.dims.N = N
    ocp.cost.cost_type = "NONLINEAR_LS"
    model.cost_y_expr = ca.vertcat(*res)
    ny = int(model.cost_y_expr.shape[0])
    ocp.cost.W = 2.0 * np.eye(ny)
    ocp.cost.yref = np.zeros(ny)
    if res_e:
        ocp.cost.cost_type_e = "NONLINEAR_LS"
        model.cost_y_expr_e = ca.vertcat(*res_e)
        ocp.cost.W_e = 2.0 * np.eye(len(wrow_e))
        ocp.cost.yref_e = np.zeros(len(wrow_e))
    else:
        ocp.cost.cost_type_e = "LINEAR_LS"
        ocp.cost.Vx_e = np.zeros((0, nx + nu))
        ocp.cost.W_e = np.zeros((0, 0))
        ocp.cost.yref_e = np.zeros(0)

    def set_h(con_, kinds_, suffix):
        nh = len(con_)
        if not nh:
            return [], []
        lh, uh = np.zeros(nh), np.zeros(nh)
        soft, zl, zu, Zl, Zu = [], [], [], [], []
        for j, (kind, t, i) in enumerate(kinds_):
            if kind == "l1":
                soft.append(j)
                w = float(t["weight"][i])
                zl.append(w), zu.append(w), Zl.append(0.0), Zu.append(0.0)
            else:
                lh[j] = -BIG
                if kind.startswith("soft"):
                    soft.append(j)
                    zl.append(0.0), Zl.append(0.0)
                    zu.append(float(t["linear"][i])), Zu.append(2.0 * float(t["quadratic"][i]))
        if suffix:
            model.con_h_expr_e = ca.vertcat(*con_)
            ocp.constraints.lh_e, ocp.constraints.uh_e = lh, uh
            ocp.constraints.idxsh_e = np.array(soft, dtype=int)
            ocp.cost.zl_e, ocp.cost.zu_e = np.array(zl), np.array(zu)
            ocp.cost.Zl_e, ocp.cost.Zu_e = np.array(Zl), np.array(Zu)
        else:
            model.con_h_expr = ca.vertcat(*con_)
            ocp.constraints.lh, ocp.constraints.uh = lh, uh
            ocp.constraints.idxsh = np.array(soft, dtype=int)
            ocp.cost.zl, ocp.cost.zu = np.array(zl), np.array(zu)
            ocp.cost.Zl, ocp.cost.Zu = np.array(Zl), np.array(Zu)
        return soft, [(kinds_[j], zl[n], zu[n]) for n, j in enumerate(soft)]

    soft_s, soft_w = set_h(con, kinds, False)
    set_h(con_e, kinds_e, True)
    ocp.constraints.idxbu = np.arange(nu)
    ocp.constraints.lbu = np.maximum(data["u_lower"][0, 0], -BIG)
    ocp.constraints.ubu = np.minimum(data["u_upper"][0, 0], BIG)
    ocp.constraints.x0 = np.concatenate([data["x0"][0] / sx, data["u_prev"][0]])
    ocp.parameter_values = lay.params(0)[0]
    o = ocp.solver_options
    o.tf = N * spec["dt"]
    o.integrator_type = "DISCRETE"
    o.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    o.hessian_approx = "GAUSS_NEWTON"
    o.nlp_solver_type = nlp
    o.qp_solver_iter_max = 100
    o.print_level = 0
    if nlp == "SQP":
        o.nlp_solver_max_iter = 50
    for k, v in {**DEFAULT_OPTIONS.get(nlp, {}), **(options or {})}.items():    # the variant's defaults, --option
        setattr(o, k, v)
    ocp.code_export_directory = os.path.join(work, f"c_generated_{name}")
    t0 = time.perf_counter()
    solver = AcadosOcpSolver(ocp, json_file=os.path.join(work, f"{name}.json"), verbose=False)
    build_s = time.perf_counter() - t0
    # stage-dependent weights: residual rows and soft rows of terms not active at a stage get weight 0
    for k in range(N):
        wk = np.array([1.0 if (r == "__R" or k in next(t["steps"] for t in spec["terms"] if t["name"] == r))
                       else 0.0 for r in wrow])
        solver.cost_set(k, "W", 2.0 * np.diag(wk))
        if soft_s:
            act = np.array([1.0 if (kk[1] is None or k in kk[1]["steps"]) else 0.0 for kk, _, _ in soft_w])
            solver.cost_set(k, "zl", np.array([a for _, a, _ in soft_w]) * act)
            solver.cost_set(k, "zu", np.array([b for _, _, b in soft_w]) * act)
    return solver, lay, build_s, f, h, sx


class StepData:
    """The per-step values of every sample as contiguous arrays, computed before the replay.

    ``xa0[s]`` the initial state ``[x0 / x_nominal; u_prev]``, ``P[s]`` the (N+1, np) stage parameters,
    ``lo[s]``/``hi[s]`` the (N, nu) input bounds; ``vary`` whether the input bounds change between samples
    (else they are the solver's built-in ``lbu``/``ubu`` and are not set per step)."""

    def __init__(self, prob: dict, lay: Layout, sx: np.ndarray):
        data, S = prob["data"], prob["S"]
        self.S, self.N, self.nu = S, prob["spec"]["N"], prob["spec"]["nu"]
        self.xa0 = np.ascontiguousarray(np.concatenate([data["x0"][:S] / sx, data["u_prev"][:S]], axis=1))
        self.P = np.ascontiguousarray(np.stack([lay.params(s) for s in range(S)]))
        self.lo = np.ascontiguousarray(np.maximum(data["u_lower"][:S], -BIG))
        self.hi = np.ascontiguousarray(np.minimum(data["u_upper"][:S], BIG))
        self.vary = not (np.all(self.lo == self.lo[:1, :1]) and np.all(self.hi == self.hi[:1, :1]))
        # stages whose input bounds differ from the previous sample's (all at the first sample): only those are
        # set -- acados keeps the values of nlp_in between solves, so the QP is the same as setting all
        chg = np.ones((S, self.N), bool)
        if S > 1:
            chg[1:] = np.any(self.lo[1:] != self.lo[:-1], axis=2) | np.any(self.hi[1:] != self.hi[:-1], axis=2)
        self.bound_stages = [np.flatnonzero(c).tolist() for c in chg] if self.vary else [[] for _ in range(S)]


class TemplateIO:
    """One step through acados_template's ``AcadosOcpSolver`` setters (``set``, ``constraints_set``, ``get``).

    Each of those calls re-declares the C function's ctypes signature, looks the field's dimension up in C
    and converts the value: about 15-25 µs per call, ~35 calls per EMPC step.  Kept as the reference
    (``--io template``) for :class:`CIO`."""

    def __init__(self, solver, sd: StepData):
        self.solver, self.sd = solver, sd

    def step(self, s: int) -> tuple[int, np.ndarray]:
        solver, sd = self.solver, self.sd
        solver.set(0, "lbx", sd.xa0[s])
        solver.set(0, "ubx", sd.xa0[s])
        Ps = sd.P[s]
        for k in range(sd.N + 1):
            solver.set(k, "p", Ps[k])
        if sd.vary:
            for k in range(sd.N):
                solver.constraints_set(k, "lbu", sd.lo[s, k])
                solver.constraints_set(k, "ubu", sd.hi[s, k])
        st = solver.solve()
        return int(st), solver.get(0, "u")


class CIO:
    """The same calls as :class:`TemplateIO`, on the same C functions of the generated solver, with their
    ctypes signatures declared once and the values passed as pointers into :class:`StepData`'s arrays
    (what a C caller of the generated solver does: no per-call Python checks), and the input bounds set
    only at the stages where they changed (``StepData.bound_stages``).

    The C functions: ``<model>_acados_update_params(capsule, stage, p, np)``,
    ``ocp_nlp_constraints_model_set(config, dims, in, stage, field, value)`` for ``lbx``/``ubx`` at stage 0
    and ``lbu``/``ubu``, ``<model>_acados_solve(capsule)`` and ``ocp_nlp_out_get(config, dims, out, 0, "u",
    value)``.  ``lib[name]`` gives function objects of our own, so acados_template's own calls (which
    re-declare the signatures of its cached ones) do not change these."""

    def __init__(self, solver, sd: StepData):
        from ctypes import c_char_p, c_int, c_void_p

        lib, name = solver.shared_lib, solver.model_name
        vp = c_void_p
        self._params = lib[f"{name}_acados_update_params"]
        self._params.argtypes, self._params.restype = [vp, c_int, vp, c_int], c_int
        self._cset = lib["ocp_nlp_constraints_model_set"]
        self._cset.argtypes, self._cset.restype = [vp, vp, vp, c_int, c_char_p, vp], c_int
        self._solve = lib[f"{name}_acados_solve"]
        self._solve.argtypes, self._solve.restype = [vp], c_int
        self._oget = lib["ocp_nlp_out_get"]
        self._oget.argtypes, self._oget.restype = [vp, vp, vp, c_int, c_char_p, vp], None
        self.capsule, self.cfg, self.dims = solver.capsule, solver.nlp_config, solver.nlp_dims
        self.nin, self.nout = solver.nlp_in, solver.nlp_out
        self.sd = sd
        self.u = np.zeros(sd.nu)
        self._u_ptr = self.u.ctypes.data
        self._np = int(sd.P.shape[2])
        # element addresses: value pointers are base + byte offset (the arrays are contiguous and kept alive)
        self._xa_ptr, self._xa_row = sd.xa0.ctypes.data, sd.xa0.strides[0]
        self._P_ptr, self._P_s, self._P_k = sd.P.ctypes.data, sd.P.strides[0], sd.P.strides[1]
        self._lo_ptr, self._hi_ptr = sd.lo.ctypes.data, sd.hi.ctypes.data
        self._b_s, self._b_k = sd.lo.strides[0], sd.lo.strides[1]

    def step(self, s: int) -> tuple[int, np.ndarray]:
        sd, cfg, dims, nin, cap = self.sd, self.cfg, self.dims, self.nin, self.capsule
        cset, params = self._cset, self._params
        xa = self._xa_ptr + s * self._xa_row
        cset(cfg, dims, nin, 0, b"lbx", xa)
        cset(cfg, dims, nin, 0, b"ubx", xa)
        base, sk, n_p = self._P_ptr + s * self._P_s, self._P_k, self._np
        for k in range(sd.N + 1):
            params(cap, k, base + k * sk, n_p)
        stages = sd.bound_stages[s]
        if stages:
            lo, hi, bk = self._lo_ptr + s * self._b_s, self._hi_ptr + s * self._b_s, self._b_k
            for k in stages:
                cset(cfg, dims, nin, k, b"lbu", lo + k * bk)
                cset(cfg, dims, nin, k, b"ubu", hi + k * bk)
        st = self._solve(cap)
        self._oget(cfg, dims, self.nout, 0, b"u", self._u_ptr)
        return int(st), self.u.copy()


class CStepIO(CIO):
    """The whole step in one compiled C function (``acados_step.c``: the calls of :class:`CIO` in C), one
    ctypes call per step: the step as a C program calling the generated solver sees it.  The shim is compiled
    with the system C compiler (which acados' own code generation needs anyway) against the wheel's
    ``libacados``."""

    def __init__(self, solver, sd: StepData):
        super().__init__(solver, sd)
        import ctypes
        import subprocess

        src = os.path.join(os.path.dirname(os.path.abspath(__file__)), "acados_step.c")
        lib_dir = os.path.join(os.environ["ACADOS_SOURCE_DIR"], "lib")
        so = os.path.join(os.getcwd(), "liblmpc_acados_step.so")
        if not os.path.exists(so) or os.path.getmtime(so) < os.path.getmtime(src):
            cmd = [os.environ.get("CC", "cc"), "-O2", "-shared", "-fPIC", src, "-o", so, f"-L{lib_dir}", "-lacados",
                   f"-Wl,-rpath,{lib_dir}"]
            r = subprocess.run(cmd, capture_output=True, text=True)
            if r.returncode != 0:
                raise RuntimeError(f"compiling {src} failed: {' '.join(cmd)}: {r.stderr.strip()}")
        vp, ci = ctypes.c_void_p, ctypes.c_int
        fn = ctypes.CDLL(so)["lmpc_acados_step"]
        fn.argtypes = [vp, vp, vp, vp, vp, vp, vp, ci, ci, vp, vp, ci, vp, vp, vp, ci, vp]
        fn.restype = ci
        self._fn = fn
        self._upd_fp = ctypes.cast(self._params, vp).value
        self._solve_fp = ctypes.cast(self._solve, vp).value
        # the stages of every sample whose bounds are set, as C int arrays kept alive here
        self._stage_arr = [np.ascontiguousarray(st, dtype=np.intc) for st in sd.bound_stages]
        self._stage_ptr = [a.ctypes.data for a in self._stage_arr]

    def step(self, s: int) -> tuple[int, np.ndarray]:
        sd = self.sd
        st = self._fn(self.cfg, self.dims, self.nin, self.nout, self.capsule, self._upd_fp, self._solve_fp,
                      sd.N, self._np, self._xa_ptr + s * self._xa_row, self._P_ptr + s * self._P_s,
                      len(self._stage_arr[s]), self._stage_ptr[s], self._lo_ptr + s * self._b_s,
                      self._hi_ptr + s * self._b_s, sd.nu, self._u_ptr)
        return int(st), self.u.copy()


IO = {"cstep": CStepIO, "ctypes": CIO, "template": TemplateIO}


def replay(prob: dict, nlp: str, work: str, io: str = "cstep", options: dict | None = None) -> dict:
    spec, data, S = prob["spec"], prob["data"], prob["S"]
    N, nu = spec["N"], spec["nu"]
    name = f"lmpc_{spec['name']}_{nlp.lower()}"
    solver, lay, build_s, f, h, sx = build(prob, nlp, work, name, options)
    sd = StepData(prob, lay, sx)
    stepper = IO[io](solver, sd)
    # start: every stage at the first measured state and previous input
    for k in range(N + 1):
        solver.set(k, "x", sd.xa0[0])
    for k in range(N):
        solver.set(k, "u", data["u_prev"][0])
    times, cpu, tt, iters, moves, status, qpit = [], [], [], [], [], [], []
    for s in range(S):
        t0, c0 = time.perf_counter(), time.thread_time()
        st, u0 = stepper.step(s)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        # statistics outside the timed step
        tt.append(float(np.ravel(solver.get_stats("time_tot"))[0]))
        iters.append(int(np.ravel(solver.get_stats("sqp_iter"))[0]))
        qpit.append(int(np.sum(solver.get_stats("qp_iter"))))
        moves.append(np.asarray(u0, dtype=float).reshape(nu).tolist())
        status.append(st)
    a = np.asarray(tt) * 1e6
    codes, counts = np.unique(status, return_counts=True)
    return {"variant": nlp, **percentiles(times), **percentiles(cpu, "step_cpu_us"),
            "step_us_all": (np.asarray(times) * 1e6).tolist(), "step_cpu_us_all": (np.asarray(cpu) * 1e6).tolist(),
            "solver_us_p50": float(np.percentile(a, 50)), "solver_us_p99": float(np.percentile(a, 99)),
            "iterations_mean": float(np.mean(iters)), "qp_iterations_mean": float(np.mean(qpit)),
            "moves": moves, "build_s": build_s,
            "statuses": {f"acados_status_{c}": int(n) for c, n in zip(codes.tolist(), counts.tolist())},
            "model_check_rel_err": check_functions(prob, f, h),
            "options": {"qp_solver": "PARTIAL_CONDENSING_HPIPM", "hessian_approx": "GAUSS_NEWTON",
                        "hpipm_mode": "BALANCE", **DEFAULT_OPTIONS.get(nlp, {}), **(options or {}),
                        "bounds_set_per_step": bool(sd.vary), "io": io}}


def _parse_option(text: str) -> tuple[str, object]:
    """``NAME=VALUE`` of ``--option``: VALUE as an int, else a float, else the string."""
    name, sep, value = text.partition("=")
    if not sep or not name.isidentifier():
        raise SystemExit(f"acados_driver.py: --option expects NAME=VALUE (an AcadosOcpOptions attribute), got {text!r}")
    for conv in (int, float):
        try:
            return name, conv(value)
        except ValueError:
            pass
    return name, value


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--problem", required=True)
    ap.add_argument("--cpu", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=None, help="replay only the first this many samples")
    ap.add_argument("--work", default="acados_work")
    ap.add_argument("--variants", nargs="+", default=["SQP_RTI", "SQP"])
    ap.add_argument("--io", choices=sorted(IO), default="cstep",
                    help="how a step sets the values and reads u_0: 'cstep' = one compiled C function calling the "
                         "generated solver (default), 'ctypes' = the same C functions bound once and called from "
                         "Python, 'template' = acados_template's setters")
    ap.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                    help="an acados solver option (AcadosOcpOptions attribute), e.g. hpipm_mode=SPEED; repeatable")
    args = ap.parse_args()
    options = dict(_parse_option(o) for o in args.option)
    _acados_env()
    pin_cpu(args.cpu)
    problem = os.path.abspath(args.problem)
    os.makedirs(args.work, exist_ok=True)
    os.chdir(args.work)
    prob = expand_grid(load_problem(problem))
    prob["S"] = min(prob["S"], args.max_steps or prob["S"])
    out = []
    for v in args.variants:
        try:
            out.append(replay(prob, v, os.getcwd(), io=args.io, options=options))
        except Exception as e:  # noqa: BLE001 - reported as a row error, not a crash of the harness
            out.append({"variant": v, "error": f"{type(e).__name__}: {e}"})
    import casadi

    emit({"tool": "acados", "casadi": casadi.__version__, "variants": out})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
