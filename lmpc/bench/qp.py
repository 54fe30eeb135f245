r"""Benchmark of the QP core: linearize + transcription update + solve for every backend, against IPOPT.

Two representative problems, both seeded:

* ``empc`` - EMPC-sized: a recurrent tanh network (15 and 5 hidden units) with state ``[NOx, soot]``,
  inputs ``[p_im, chi, w_inj]``, measured disturbance ``[N_e]``, ``N = 10``, velocity (rate-based) form,

  .. math::

      \sum_k \alpha (p^{trg}_k - p_k)^2 + \beta (\chi^{trg}_k - \chi_k)^2 + \gamma |w^{trg}_k - w_k|
      + \eta |\mathrm{NOx}_{k}| + \zeta \varepsilon_k + \Delta u_k^\top R \Delta u_k,\quad
      \mathrm{soot}_k \le \mathrm{lim} + \varepsilon_k,\ 0.9 w^{trg}_k \le w_k \le w^{trg}_k;

* ``airpath`` - airpath-sized: a stable random nonlinear model with 8 states, 2 inputs and 2 nonlinear
  outputs, ``N = 20``, quadratic output tracking, input effort and rate penalty, input bounds.

Each problem runs a closed-loop-like sequence (shift the previous plan, re-linearize, update the QP in
place, solve, apply the first input to a slightly mismatched plant).  Per backend, every phase of a step
is timed separately (p50/p99, the first step with the solver setup left out): ``linearize``,
``transcription`` (the QP update in place), ``backend_update`` (loading the new values into the solver,
e.g. OSQP's refactorization when ``A`` changed), ``solve`` and ``readback`` (trajectories from the
solution); ``total = linearize + transcription + backend_update + solve``.  ``update_us_*`` is the
transcription update alone, replayed back to back over the same sequence.  Also: iterations, warm
against cold start, the largest deviation from a high-accuracy reference solution of the same QP
(``agree_max_abs_err``, in scaled units), and the IPOPT time on the same problem.  The JSON carries the
goals (``goal_total_us_p50`` = 100, ``goal_update_us_p50`` = 30 for the EMPC-sized problem with the
fastest backend) and ``meets_goals``.  The process is pinned to one core (``--cpu``, default 0).  ``main`` prints one JSON object; ``--export DIR`` also writes every generated
QP as ``.npz`` files in the qpsolvers/qpbenchmark format (``P, q, G, h, A, b, lb, ub``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from ..result import finite_percentile

__all__ = ["main", "empc_problem", "airpath_problem", "run_problem"]


# ============================================================================ problems
def _tanh_net_casadi(sizes, seed, nx, nu, nd, xnom, unom, dnom, leak):
    import casadi as ca

    rng = np.random.default_rng(seed)
    n_in = nx + nu + nd
    dims = [n_in, *sizes, nx]
    Ws = [rng.normal(scale=1.0 / np.sqrt(dims[i]), size=(dims[i + 1], dims[i])) for i in range(len(dims) - 1)]
    bs = [rng.normal(scale=0.1, size=dims[i + 1]) for i in range(len(dims) - 1)]
    Ws[-1] *= 0.3
    x, u, d = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("d", nd)
    z = ca.vertcat(x / ca.DM(xnom), u / ca.DM(unom), d / ca.DM(dnom))
    a = z
    for i in range(len(Ws) - 1):
        a = ca.tanh(ca.mtimes(ca.DM(Ws[i]), a) + ca.DM(bs[i]))
    out = ca.mtimes(ca.DM(Ws[-1]), a) + ca.DM(bs[-1])
    f = ca.DM(xnom) * (leak * x / ca.DM(xnom) + (1 - leak) * (1.0 + out))
    return x, u, d, f


def empc_problem(seed: int = 0, N: int = 10):
    """Return the EMPC-sized OCP, its model, a mismatched plant and a parameter generator ``params(k)``."""
    from ..models import CasadiModel
    from ..ocp import OCP, Affine, Param
    from ..signals import SignalSpec

    xnom, unom, dnom = np.array([500.0, 2.0]), np.array([150.0, 0.2, 50.0]), np.array([1500.0])
    x, u, d, f = _tanh_net_casadi((15, 5), seed, 2, 3, 1, xnom, unom, dnom, leak=0.6)
    specs: dict[str, Any] = dict(state_specs=(SignalSpec("nox_ppm", "ppm", 500.0), SignalSpec("soot_pct", "%", 2.0)),
                                 input_specs=(SignalSpec("p_im", "kPa", 150.0), SignalSpec("chi_egr", "-", 0.2),
                                              SignalSpec("w_inj", "mg/stroke", 50.0)),
                                 disturbance_specs=(SignalSpec("N_e", "rpm", 1500.0),))
    model = CasadiModel(x, u, f, d=d, name="empc_rnn", **specs)
    plant = CasadiModel(x, u, f * 1.02 + np.array([5.0, 0.02]), d=d, name="empc_plant", **specs)
    ocp = OCP(model, N, 0.1, form="velocity", name="empc")
    ocp.add_tracking("u", [1.0 / 150.0 ** 2, 1.0 / 0.2 ** 2], reference=Param("uv_trg"), index=[0, 1],
                     name="airpath_targets")
    ocp.add_l1(Affine(u=[0.0, 0.0, -1.0], const=Param("w_trg")), weight=1.0 / 50.0, name="fuel")
    ocp.add_l1(Affine(x=[1.0, 0.0]), weight=0.5 / 500.0, name="nox")
    ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=Param("soot_lim"), linear=10.0, quadratic=10.0, name="soot")
    ocp.set_rate_penalty(np.diag([0.1 / 150.0 ** 2, 0.1 / 0.2 ** 2, 0.1 / 50.0 ** 2]))
    ocp.set_input_bounds(Param("u_lo"), Param("u_hi"))

    def params(k: int, x0, x_prev, u_prev, d_prev) -> dict[str, Any]:
        t = (k + np.arange(N)) * 0.1
        w_trg = 45.0 + 10.0 * np.sin(0.3 * t)
        ne = 1500.0 + 300.0 * np.sin(0.2 * t)
        uv = np.stack([140.0 + 20.0 * np.sin(0.25 * t), 0.2 + 0.05 * np.cos(0.15 * t)], axis=1)
        lo = np.stack([np.full(N, 100.0), np.full(N, 0.0), 0.9 * w_trg], axis=1)
        hi = np.stack([np.full(N, 250.0), np.full(N, 0.4), w_trg], axis=1)
        return {"x0": x0, "x_prev": x_prev, "u_prev": u_prev, "d": ne[:, None], "d_prev": d_prev,
                "uv_trg": uv, "w_trg": w_trg, "soot_lim": 2.0, "u_lo": lo, "u_hi": hi}

    x_init = np.array([450.0, 1.8])
    u_init = np.array([140.0, 0.2, 45.0])
    return ocp, model, plant, params, x_init, u_init


def airpath_problem(seed: int = 1, N: int = 20):
    """Return the airpath-sized OCP (8 states, 2 inputs, 2 nonlinear outputs), model, plant and parameters."""
    import casadi as ca

    from ..models import CasadiModel
    from ..ocp import OCP, Param

    rng = np.random.default_rng(seed)
    nx, nu = 8, 2
    Q, _ = np.linalg.qr(rng.normal(size=(nx, nx)))
    A = Q @ np.diag(rng.uniform(0.5, 0.92, nx)) @ Q.T
    B = rng.normal(scale=0.3, size=(nx, nu))
    M = rng.normal(scale=0.5, size=(nx, nx))
    G = rng.normal(scale=0.5, size=(nx, nu))
    C = rng.normal(size=(2, nx)) / np.sqrt(nx)
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)

    def build(gain):
        f = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u) + gain * 0.1 * ca.tanh(ca.mtimes(ca.DM(M), x)
                                                                                     + ca.mtimes(ca.DM(G), u))
        h = ca.vertcat(ca.mtimes(ca.DM(C[0]).T, x), 1.0 / (1.0 + ca.exp(-ca.mtimes(ca.DM(C[1]).T, x))))
        return CasadiModel(x, u, f, h=h, name=f"airpath_{gain}")

    model, plant = build(1.0), build(1.15)
    ocp = OCP(model, N, 0.02, form="positional", name="airpath")
    ocp.add_tracking("y", [10.0, 50.0], reference=Param("yref"), name="track")
    ocp.add_tracking("u", 0.01, name="effort")
    ocp.set_rate_penalty(0.5)
    ocp.set_input_bounds(-1.0, 1.0)

    def params(k: int, x0, x_prev, u_prev, d_prev) -> dict[str, Any]:
        t = (k + np.arange(N + 1)) * 0.02
        yref = np.stack([0.3 * np.sin(1.5 * t), 0.5 + 0.1 * np.sign(np.sin(0.8 * t))], axis=1)
        return {"x0": x0, "u_prev": u_prev, "yref": yref}

    return ocp, model, plant, params, np.zeros(nx), np.zeros(nu)


PROBLEMS = {"empc": empc_problem, "airpath": airpath_problem}

#: Goals of the QP core for the EMPC-sized problem with the fastest backend (one core, p50):
#: linearize + transcription update + backend update + solve, and the transcription update alone.
GOAL_TOTAL_US_P50 = 100.0
GOAL_UPDATE_US_P50 = 30.0


# ============================================================================ runner
def run_problem(name: str, backends: list[str], steps: int, ipopt_steps: int, export: Path | None,
                export_every: int, seed: int, tol: str, jit: bool = True,
                backend_options: dict[str, dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """Run one problem through every backend; returns one record per backend (see module docstring)."""
    from ..linearize import linearize, shift
    from ..nmpc import NMPC
    from ..qp.backends import make_solver
    from ..qp.transcription import SparseTranscription
    from ..studies.qpset import write_qp_npz

    ocp, model, plant, make_params, x_init, u_init = PROBLEMS[name](seed=seed)
    model.jit = jit
    N = ocp.N
    tr = SparseTranscription(ocp, scaling=True)
    needs_y = tr.uses_y

    # ---- closed-loop-like sequence driven by a high-accuracy reference solver; the same QP sequence
    # is then replayed for every backend (so all backends see identical problems)
    ref_solver = make_solver("clarabel", tol="high", warm_start=False)
    X = np.tile(x_init, (N + 1, 1))
    U = np.tile(u_init, (N, 1))
    x, x_prev, u_prev = x_init.copy(), x_init.copy(), u_init.copy()
    d_prev = np.zeros(ocp.nd)
    seq: list[dict[str, Any]] = []
    lin_times = []
    params_seq = []
    for k in range(steps):
        p = make_params(k, x, x_prev, u_prev, d_prev)
        D = ocp.runtime(p)["D"]
        Xs, Us = shift(X, U, x)
        t0 = time.perf_counter()
        lin = linearize(model, Xs, Us, D, outputs=needs_y)
        lin_times.append(time.perf_counter() - t0)
        qp = tr.update(lin, p)
        if k == 0:
            ref_solver.setup(qp)
        else:
            ref_solver.update(qp)
        sol = ref_solver.solve()
        if not sol.ok or sol.x is None:
            raise RuntimeError(f"reference solve failed at step {k}: {sol.status}")
        plan = tr.solution(sol)
        if plan.x is None or plan.u is None:
            raise RuntimeError(f"reference solve at step {k}: no trajectories read back")
        seq.append({"lin": lin, "params": p, "z_ref": sol.x.copy(), "Xs": Xs, "Us": Us, "D": D})
        params_seq.append(p)
        if export is not None and k % export_every == 0:
            write_qp_npz(qp, export / f"{name}_{k:04d}.npz")
        X, U = plan.x, plan.u
        u_apply = U[0]
        x_next = plant.step(x, u_apply, D[0] if ocp.nd else None)
        x_prev, x, u_prev = x, x_next, u_apply
        d_prev = D[0]

    # ---- update timing alone (same sequence)
    upd = []
    for s in seq:
        t0 = time.perf_counter()
        tr.update(s["lin"], s["params"])
        upd.append(time.perf_counter() - t0)

    # ---- IPOPT on the same problems (warm-started from its previous solution)
    nm = NMPC(ocp, tol=1e-6, max_iter=200, warm_start_dual=True)
    ip_times = []
    for s in seq[:ipopt_steps]:
        r = nm.solve(s["params"])
        ip_times.append(r.solve_time)
    ipopt_ms = finite_percentile(ip_times, 50) * 1e3

    records: list[dict[str, Any]] = []
    for spec in backends:
        bname, _, btol = spec.partition("@")
        opts = dict((backend_options or {}).get(spec, {}))
        for warm in (True, False):
            try:
                solver = make_solver(bname, tol=btol or tol, warm_start=warm, **opts)
            except Exception as e:  # not installed / option not supported
                records.append({"problem": name, "backend": spec, "warm_start": warm, "error": str(e)})
                continue
            # per step (the first step, which includes the solver setup, is left out of the timings):
            # linearize -> transcription update -> backend update -> solve -> read back
            ph: dict[str, list[float]] = {k: [] for k in ("linearize", "transcription", "backend_update", "solve",
                                                          "readback", "total")}
            iters: list[float] = []
            errs: list[float] = []
            statuses: dict[str, int] = {}
            setup_us = float("nan")
            pc = time.perf_counter
            for k, s in enumerate(seq):
                t0 = pc()
                lin = linearize(model, s["Xs"], s["Us"], s["D"], outputs=needs_y)
                t1 = pc()
                qp = tr.update(lin, s["params"])
                t2 = pc()
                try:
                    if k == 0:
                        solver.setup(qp)
                    else:
                        solver.update(qp)
                    t3 = pc()
                    sol = solver.solve()
                    t4 = pc()
                    tr.solution(sol)
                    t5 = pc()
                except Exception as e:  # pragma: no cover - backend failure is data, not a crash
                    statuses["exception"] = statuses.get("exception", 0) + 1
                    records.append({"problem": name, "backend": spec, "warm_start": warm, "error": repr(e)})
                    break
                if k == 0:
                    setup_us = (t3 - t2) * 1e6
                else:
                    for key, dt in (("linearize", t1 - t0), ("transcription", t2 - t1), ("backend_update", t3 - t2),
                                    ("solve", t4 - t3), ("readback", t5 - t4), ("total", t4 - t0)):
                        ph[key].append(dt)
                iters.append(sol.iterations)
                statuses[sol.status.value] = statuses.get(sol.status.value, 0) + 1
                if sol.x is not None:
                    errs.append(float(np.max(np.abs(sol.x - s["z_ref"]))))
            else:
                us = {f"{key}_us_{q}": finite_percentile(v, int(q[1:])) * 1e6 for key, v in ph.items() for q in ("p50", "p99")}
                total_p50 = finite_percentile(ph["total"], 50)
                records.append({
                    "problem": name, "backend": spec, "warm_start": warm, "tol": btol or tol, "options": opts,
                    "steps": len(seq),
                    "n": tr.qp.n, "m": tr.qp.m, "nnz_P": int(tr.qp.P.nnz), "nnz_A": int(tr.qp.A.nnz),
                    # transcription update alone, replayed back to back over the same sequence
                    "update_us_p50": finite_percentile(upd, 50) * 1e6, "update_us_p99": finite_percentile(upd, 99) * 1e6,
                    # phases inside the closed-loop-like sequence; total = linearize + transcription
                    # update + backend update + solve (read back reported apart)
                    "linearize_us_p50": us["linearize_us_p50"], "linearize_us_p99": us["linearize_us_p99"],
                    "transcription_us_p50": us["transcription_us_p50"],
                    "transcription_us_p99": us["transcription_us_p99"],
                    "backend_update_us_p50": us["backend_update_us_p50"],
                    "backend_update_us_p99": us["backend_update_us_p99"],
                    "solve_us_p50": us["solve_us_p50"], "solve_us_p99": us["solve_us_p99"],
                    "readback_us_p50": us["readback_us_p50"], "readback_us_p99": us["readback_us_p99"],
                    "total_us_p50": us["total_us_p50"], "total_us_p99": us["total_us_p99"],
                    "setup_us": setup_us,
                    "iterations_p50": finite_percentile(iters, 50), "iterations_max": int(max(iters)) if iters else 0,
                    "agree_max_abs_err": float(max(errs)) if errs else float("nan"),
                    "statuses": statuses,
                    "ipopt_ms_p50": ipopt_ms, "ipopt_steps": len(ip_times),
                    "ipopt_ratio": (ipopt_ms * 1e-3) / total_p50 if total_p50 > 0 else float("nan"),
                })
    return records


def main(argv: list[str] | None = None) -> int:
    """``python bench/qp.py [--problems empc airpath] [--backends ...] [--steps 200] [--export DIR]``."""
    ap = argparse.ArgumentParser(prog="bench qp", description=__doc__.split("\n\n")[0])
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=list(PROBLEMS))
    ap.add_argument("--backends", nargs="+", default=None,
                    help="backend specs NAME[@TOL] (default: osqp, osqp@low, clarabel "
                         "and every installed qpsolvers:<name> except duplicates; cvxpy only when named)")
    ap.add_argument("--backend-options", type=json.loads, default=None,
                    help='JSON mapping a backend spec to make_solver options, e.g. \'{"osqp@low": {"rho": 0.1}}\'')
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--ipopt-steps", type=int, default=50)
    ap.add_argument("--tol", default="mid")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--export", type=Path, default=None, help="folder for the qpbenchmark .npz test set")
    ap.add_argument("--export-every", type=int, default=10)
    ap.add_argument("--output", type=Path, default=None, help="also write the JSON to this file")
    ap.add_argument("--no-jit", action="store_true", help="evaluate the CasADi models interpreted (no C JIT)")
    ap.add_argument("--cpu", type=int, default=0, help="pin the process to this core (-1: no pinning)")
    a = ap.parse_args(argv)
    out = run(a.problems, a.backends, steps=a.steps, ipopt_steps=a.ipopt_steps, tol=a.tol, seed=a.seed,
              export=a.export, export_every=a.export_every, jit=not a.no_jit, backend_options=a.backend_options,
              cpu=a.cpu)
    text = json.dumps(out, indent=2, default=float)
    print(text)
    if a.output is not None:
        from ..io import write_text_atomic

        write_text_atomic(a.output, text + "\n")
    return 0


def run(problems=tuple(PROBLEMS), backends: list[str] | None = None, *, steps: int = 200, ipopt_steps: int = 50,
        tol: str = "mid", seed: int = 0, export: Path | None = None, export_every: int = 10, jit: bool = True,
        backend_options: dict[str, dict[str, Any]] | None = None, cpu: int = 0) -> dict[str, Any]:
    """Return the benchmark's JSON object: :func:`run_problem` for each problem, pinned to core ``cpu``.

    Raises
    ------
    ConfigurationError
        If ``steps`` is below 2.
    """
    from ..io import machine_info, package_versions, pinned_to_core
    from ..qp.backends import available_solvers

    if steps < 2:
        raise ConfigurationError(f"--steps must be >= 2, got {steps}")
    if backends is None:
        inst = available_solvers()
        backends = [b for b in inst if b in ("osqp", "clarabel")]
        if "osqp" in inst:
            backends.insert(1, "osqp@low")
        backends += [b for b in inst if b.startswith("qpsolvers:") and b not in ("qpsolvers:osqp", "qpsolvers:scs",
                                                                               "qpsolvers:clarabel", "qpsolvers:cvxopt",
                                                                               "qpsolvers:ecos")]
    backend_options = dict(backend_options or {})   # every backend with its library defaults otherwise
    if export is not None:
        export = Path(export)
        export.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.perf_counter()
    from ..io import stdout_to_stderr

    # "on one core" (the affinity is restored on return); solvers may print banners from C (e.g. HiGHS)
    with pinned_to_core(cpu), stdout_to_stderr():
        for pname in problems:
            results += run_problem(pname, backends, steps, min(ipopt_steps, steps), export,
                                   export_every, seed + (0 if pname == "empc" else 1), tol, jit=jit,
                                   backend_options=backend_options)
    ok = [r for r in results if "error" not in r and r["problem"] == "empc" and r["warm_start"]]
    best = min(ok, key=lambda r: r["total_us_p50"]) if ok else None
    summary = None
    if best is not None:
        summary = {
            "problem": "empc", "fastest_backend": best["backend"], "total_us_p50": best["total_us_p50"],
            "total_us_p99": best["total_us_p99"], "update_us_p50": best["update_us_p50"],
            "transcription_us_p50": best["transcription_us_p50"], "linearize_us_p50": best["linearize_us_p50"],
            "backend_update_us_p50": best["backend_update_us_p50"], "solve_us_p50": best["solve_us_p50"],
            "goal_total_us_p50": GOAL_TOTAL_US_P50, "goal_update_us_p50": GOAL_UPDATE_US_P50,
            "meets_goals": bool(best["total_us_p50"] <= GOAL_TOTAL_US_P50
                                and best["update_us_p50"] <= GOAL_UPDATE_US_P50),
            "ipopt_ms_p50": best["ipopt_ms_p50"], "ipopt_ratio": best["ipopt_ratio"]}
    out = {
        "benchmark": "qp", "results": results,
        "goal_total_us_p50": GOAL_TOTAL_US_P50, "goal_update_us_p50": GOAL_UPDATE_US_P50,
        "meets_goals": bool(summary and summary["meets_goals"]), "cpu": cpu,
        "summary": summary,
        "export": None if export is None else str(export), "jit": jit,
        "wall_s": time.perf_counter() - t0, "machine": machine_info(), "versions": package_versions(),
    }
    return out
