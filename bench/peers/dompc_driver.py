"""do-mpc side of ``lmpc bench peers``: build the exported OCP as a do-mpc MPC (CasADi + IPOPT), replay.

Run in the do-mpc environment (``bench/peers/make_envs.sh``): ``python dompc_driver.py --problem P.npz``.
Prints one JSON line with the step times of ``make_step`` (time-varying parameters, bounds, IPOPT), IPOPT's
iterations and the first moves.

How the OCP is written (see ``common.py`` for the data):

* a ``discrete`` do-mpc model with the state ``xa = [x; u_prev]`` (``u_prev+ = u``), the input ``u`` and a
  time-varying parameter vector ``p`` per stage (disturbances, the term data); ``x+ = f(x, u, d)``; a
  non-uniform grid (``OCP.stage_steps``) is written on the model-step grid with the input held inside a stage
  (``common.expand_grid``), since a do-mpc model is the same at every stage;
* do-mpc evaluates the stage cost ``lterm`` and the nonlinear constraints at ``(x_k, u_k)``, k = 0..N-1, and
  has no terminal constraints, so every term on the state is written on the *predicted* state
  ``x_{k+1} = f(x_k, u_k, d_k)`` at stage k (with the data of step k+1); input terms at ``u_k``;
* quadratic terms and the rate penalty ``(u - u_prev)' R (u - u_prev)`` in ``lterm`` (``mterm = 0``);
* 1-norms ``w |e|``: two soft nonlinear constraints ``e <= 0`` and ``-e <= 0`` (``set_nl_cons(...,
  soft_constraint=True, penalty_term_cons=w)``): do-mpc adds one slack per row and stage,
  ``g - eps <= 0``, ``eps >= 0``, with the cost ``w eps`` -- the two slacks are the epigraph of ``|e|``;
* soft bounds (the soot limit): ``e - upper <= 0`` soft with ``penalty_term_cons`` = the linear penalty
  (do-mpc's slack penalty is linear; a quadratic soft penalty is not expressible and is refused);
* input bounds per stage through ``lb_opt_x``/``ub_opt_x`` (they change every step); rate bounds as hard
  nonlinear constraints on ``u - u_prev``.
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
)


def build(prob: dict):
    import casadi as ca
    import do_mpc

    spec, data = prob["spec"], prob["data"]
    N, nx, nu, nd = spec["N"], spec["nx"], spec["nu"], spec["nd"]
    f, h = decode_function(spec["f"], "f"), decode_function(spec["h"], "h")
    # parameter layout per stage k: d_k, m_k, then per term: active flag, const (m) [, lower, upper]
    off, n_p = {}, nd + 1
    for t in spec["terms"]:
        off[t["name"]] = n_p
        n_p += 1 + t["m"] * (3 if t["kind"] in ("bound", "soft") else 1)
    if spec["rate_bounds"]:
        off["__rate"] = n_p
        n_p += 2 * nu
    model = do_mpc.model.Model("discrete", "SX")
    x = model.set_variable("_x", "x", (nx, 1))
    up = model.set_variable("_x", "up", (nu, 1))
    u = model.set_variable("_u", "u", (nu, 1))
    p = model.set_variable("_tvp", "p", (n_p, 1))
    d = p[:nd]
    steps = spec["stage_steps"]
    xn = f(x, u, d)
    if any(s != 1 for s in steps):
        raise NotImplementedError("a non-uniform grid must be expanded first (common.expand_grid)")
    model.set_rhs("x", xn)
    model.set_rhs("up", u)
    model.setup()
    # the cost and the constraints are written on the set-up model's symbols
    x, up, u, p = model.x["x"], model.x["up"], model.u["u"], model.tvp["p"]
    d = p[:nd]
    xn = f(x, u, d)
    if any(s != 1 for s in steps):
        raise NotImplementedError("a non-uniform grid must be expanded first (common.expand_grid)")
    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = N
    mpc.settings.t_step = spec["dt"]
    mpc.settings.store_full_solution = False
    mpc.settings.supress_ipopt_output()
    yn = h(xn, u, d)
    lterm = ca.SX(0)
    for t in spec["terms"]:
        o, mm = off[t["name"]], t["m"]
        uses_x = bool(np.any(t["Gx"] != 0) or np.any(t["Gy"] != 0))
        uses_u = bool(np.any(t["Gu"] != 0))
        if uses_x and uses_u:
            raise NotImplementedError(f"term {t['name']!r} mixes state and input: not written for do-mpc")
        if not uses_x and N in t["steps"]:
            raise NotImplementedError(f"input term {t['name']!r} at step N: not written for do-mpc")
        act, g = p[o], p[o + 1:o + 1 + mm]
        e = (ca.mtimes(ca.DM(t["Gx"]), xn) + ca.mtimes(ca.DM(t["Gy"]), yn)) if uses_x else ca.mtimes(ca.DM(t["Gu"]), u)
        e = e + g
        if t["kind"] == "quadratic":
            lterm += act * ca.mtimes([e.T, ca.DM(t["weight"]), e])
        elif t["kind"] == "l1":
            for i in range(mm):
                w = float(t["weight"][i])
                mpc.set_nl_cons(f"{t['name']}_pos{i}", act * e[i], ub=0.0, soft_constraint=True, penalty_term_cons=w)
                mpc.set_nl_cons(f"{t['name']}_neg{i}", -act * e[i], ub=0.0, soft_constraint=True, penalty_term_cons=w)
        elif t["kind"] in ("bound", "soft"):
            lo, hi = p[o + 1 + mm:o + 1 + 2 * mm], p[o + 1 + 2 * mm:o + 1 + 3 * mm]
            soft = t["kind"] == "soft"
            for i in range(mm):
                if soft and float(t["quadratic"][i]) != 0.0:
                    raise NotImplementedError(f"soft bound {t['name']!r}: do-mpc's slack penalty is linear only")
                kw = {"soft_constraint": True, "penalty_term_cons": float(t["linear"][i])} if soft else {}
                if np.any(np.isfinite(data[f"{t['name']}.upper"][:, :, i])):
                    mpc.set_nl_cons(f"{t['name']}_hi{i}", e[i] - hi[i], ub=0.0, **kw)
                if np.any(np.isfinite(data[f"{t['name']}.lower"][:, :, i])):
                    mpc.set_nl_cons(f"{t['name']}_lo{i}", lo[i] - e[i], ub=0.0, **kw)
        else:
            raise NotImplementedError(f"term kind {t['kind']!r} ({t['name']}) is not written for do-mpc")
    if spec["R"] is not None:
        du = u - up
        lterm += ca.mtimes([du.T, ca.DM(spec["R"]), du])
    if spec["rate_bounds"]:
        o = off["__rate"]
        mpc.set_nl_cons("rate_hi", (u - up) - p[o + nu:o + 2 * nu], ub=0.0)
        mpc.set_nl_cons("rate_lo", p[o:o + nu] - (u - up), ub=0.0)
    mpc.set_objective(lterm=lterm, mterm=ca.SX(0))
    tvp = mpc.get_tvp_template()
    holder = {"P": None}

    def tvp_fun(t_now):
        P = holder["P"]
        if P is None:                       # the set-up's call: the template (zeros)
            return tvp
        for k in range(N + 1):
            tvp["_tvp", k, "p"] = P[k]
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    mpc.setup()
    return mpc, holder, off, n_p, f, h


def stage_params(spec: dict, data: dict, s: int, off: dict, n_p: int) -> np.ndarray:
    """(N+1, n_p): stage k holds the data of step k for input terms and of step k+1 for state terms."""
    N, nd, nu = spec["N"], spec["nd"], spec["nu"]
    P = np.zeros((N + 1, n_p))
    P[:N, :nd] = data["D"][s]
    P[N, :nd] = data["D"][s][N - 1]
    P[:N, nd] = spec["stage_steps"]
    P[N, nd] = 1
    for t in spec["terms"]:
        o, mm = off[t["name"]], t["m"]
        uses_x = bool(np.any(t["Gx"] != 0) or np.any(t["Gy"] != 0))
        shift = 1 if uses_x else 0
        c = data[f"{t['name']}.const"][s]
        if t["kind"] in ("bound", "soft"):
            P[:, o + 1 + mm:o + 1 + 2 * mm] = -BIG
            P[:, o + 1 + 2 * mm:o + 1 + 3 * mm] = BIG
        for i, k in enumerate(t["steps"]):
            j = k - shift               # the stage whose (x_{j+1} or u_j) is step k
            if j < 0 or j >= N:
                continue
            P[j, o] = 1.0
            P[j, o + 1:o + 1 + mm] = c[i]
            if t["kind"] in ("bound", "soft"):
                P[j, o + 1 + mm:o + 1 + 2 * mm] = np.maximum(data[f"{t['name']}.lower"][s][i], -BIG)
                P[j, o + 1 + 2 * mm:o + 1 + 3 * mm] = np.minimum(data[f"{t['name']}.upper"][s][i], BIG)
    if spec["rate_bounds"]:
        o = off["__rate"]
        P[:N, o:o + nu] = np.maximum(data["du_lower"][s], -BIG)
        P[:N, o + nu:o + 2 * nu] = np.minimum(data["du_upper"][s], BIG)
    return P


def replay(prob: dict) -> dict:
    spec, data, S = prob["spec"], prob["data"], prob["S"]
    N, nu = spec["N"], spec["nu"]
    t0 = time.perf_counter()
    mpc, holder, off, n_p, f, h = build(prob)
    build_s = time.perf_counter() - t0
    P = [stage_params(spec, data, s, off, n_p) for s in range(S)]
    lo, hi = data["u_lower"], data["u_upper"]
    xa0 = np.concatenate([data["x0"][0], data["u_prev"][0]]).reshape(-1, 1)
    mpc.x0 = xa0
    mpc.u0 = data["u_prev"][0].reshape(-1, 1)
    mpc.set_initial_guess()
    times, cpu, iters, moves, status = [], [], [], [], []
    for s in range(S):
        t0, c0 = time.perf_counter(), time.thread_time()
        holder["P"] = P[s]
        for k in range(N):
            mpc.lb_opt_x["_u", k, 0, "u"] = lo[s, k]
            mpc.ub_opt_x["_u", k, 0, "u"] = hi[s, k]
        xa = np.concatenate([data["x0"][s], data["u_prev"][s]]).reshape(-1, 1)
        u0 = mpc.make_step(xa)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        st = mpc.solver_stats
        iters.append(int(st.get("iter_count", 0)))
        status.append(str(st.get("return_status", "?")))
        moves.append(np.asarray(u0, dtype=float).reshape(-1)[:nu].tolist())
    codes, counts = np.unique(status, return_counts=True)
    import do_mpc

    return {"variant": "ipopt", **percentiles(times), **percentiles(cpu, "step_cpu_us"),
            "step_us_all": (np.asarray(times) * 1e6).tolist(), "step_cpu_us_all": (np.asarray(cpu) * 1e6).tolist(),
            "iterations_mean": float(np.mean(iters)), "moves": moves, "build_s": build_s,
            "statuses": dict(zip(codes.tolist(), [int(c) for c in counts])),
            "model_check_rel_err": check_functions(prob, f, h), "version": do_mpc.__version__,
            "options": {"nlpsol": "ipopt (do-mpc defaults, output suppressed)"}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--problem", required=True)
    ap.add_argument("--cpu", type=int, default=0)
    ap.add_argument("--max-steps", type=int, default=None, help="replay only the first this many samples")
    ap.add_argument("--work", default=".")
    args = ap.parse_args()
    pin_cpu(args.cpu)
    prob = expand_grid(load_problem(os.path.abspath(args.problem)))
    prob["S"] = min(prob["S"], args.max_steps or prob["S"])
    try:
        out = [replay(prob)]
    except Exception as e:  # noqa: BLE001 - reported as a row error, not a crash of the harness
        out = [{"variant": "ipopt", "error": f"{type(e).__name__}: {e}"}]
    import casadi

    emit({"tool": "dompc", "casadi": casadi.__version__, "variants": out})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
