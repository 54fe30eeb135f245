r"""lmpc side by side with acados and do-mpc on the same two OCPs (prints one JSON object).

Problems (both taken from the code at run time, not copied):

* ``empc`` -- the EMPC OCP of scenario C (:func:`lmpc.control.empc.build_empc_ocp`: the shipped RNN,
  N = 10, tracking of the map targets, the 1-norms of the fuel deviation and of NOx, the soft soot limit,
  the rate penalty, the input bounds);
* ``airpath`` -- the feed-forward OCP of the airpath MPC (``AirpathMPC().ocp_ff``: the airpath model, the
  controller's default horizon, output tracking, target tracking, rate penalty, input and rate bounds).

**The same sequence for every tool.**  One closed-loop run of the hierarchical loop (engine + FNN at 5 ms,
airpath MPC at 20 ms, EMPC of scenario C at 0.1 s, rti + OSQP) over a WHTC excerpt records, at every EMPC
and every feed-forward solve, the runtime values of the OCP (measured state, previous input, disturbances,
targets, bounds).  Every tool then replays that recorded sequence in order, warm-starting from its own
previous solution, on one core, in one run.  The first move of every step is compared with IPOPT's
optimum of the same OCP (lmpc's :class:`~lmpc.nmpc.NMPC`, tol 1e-6, the ``lmpc/ipopt`` row): the error
is the largest deviation over the inputs in units of their nominal magnitudes (``move_err_vs_ipopt`` =
the maximum over the steps, ``move_err_vs_ipopt_p50`` the median).

**The peers** run in their own virtual environments (``bench/peers/make_envs.sh``; reused when present,
``--make-envs`` creates them).  They get the problem as data (``problem_<name>.npz``: the OCP terms and
the model's CasADi expression graph as an instruction list, see ``bench/peers/common.py``) and print JSON
timings and moves (``bench/peers/acados_driver.py``, ``bench/peers/dompc_driver.py``).  A tool whose
environment is absent is skipped with the reason in ``skipped``.

Rows: ``problem``, ``tool``, ``variant``, ``step_us_p50``/``p99``/``max`` (wall time of the whole step as
the caller sees it: setting the parameters, the solve, reading the first move), ``step_cpu_us_*`` (the same
step's CPU time, ``time.thread_time``: robust against the other jobs of a shared machine; the goals use it),
``solver_us_p50`` (the tool's own solver time where it reports one), ``iterations_mean``,
``move_err_vs_ipopt`` (+ ``_p50``, ``_p99``), and for lmpc rows ``ratio_to_acados_rti`` /
``ratio_to_acados_rti_cpu`` (lmpc step p50 / acados SQP_RTI step p50 of the same problem).  ``goals`` holds
the issue's ratios; ``out/peers`` also gets ``peers.json``, ``step_times.json`` (CPU µs per step) and
``moves.json`` (the first moves per row).

``--docs`` rewrites ``docs/peers.md`` (table, goals) and ``docs/img/peers_steps.png`` from this run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["main", "encode_function", "export_problem", "record_sequences", "replay_lmpc_empc",
           "replay_lmpc_airpath", "move_errors", "peer_python"]

REPO = Path(__file__).resolve().parents[2]
PEERS_DIR = REPO / "bench" / "peers"
TOOLS = ("lmpc", "acados", "dompc")
PROBLEMS = ("empc", "airpath")


# ================================================================================================ export
def encode_function(fn: Any) -> dict[str, Any]:
    """Return a CasADi SX ``Function`` as a version-independent instruction list.

    Operation names, registers, constants; ``bench/peers/common.py: decode_function`` rebuilds it with any
    CasADi version.
    """
    import casadi as ca

    if not fn.is_a("SXFunction"):
        fn = fn.expand()
    names = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_") and isinstance(getattr(ca, n), int)}
    ins = []
    for k in range(fn.n_instructions()):
        op = fn.instruction_id(k)
        c = float(fn.instruction_constant(k)) if op == ca.OP_CONST else 0.0
        ins.append([names[op], [int(i) for i in fn.instruction_input(k)], [int(i) for i in fn.instruction_output(k)], c])
    for i in range(fn.n_in()):
        if not fn.sparsity_in(i).is_dense() or fn.size2_in(i) != 1:
            raise ConfigurationError(f"{fn.name()}: input {i} must be a dense column vector")
    return {"names_in": list(fn.name_in()), "names_out": list(fn.name_out()),
            "sizes_in": [int(fn.numel_in(i)) for i in range(fn.n_in())],
            "sizes_out": [int(fn.numel_out(i)) for i in range(fn.n_out())], "instructions": ins}


def _dense_out(fn: Any) -> Any:
    import casadi as ca

    ins = fn.sx_in() if fn.is_a("SXFunction") else [ca.SX.sym(f"i{i}", fn.numel_in(i)) for i in range(fn.n_in())]
    return ca.Function(fn.name(), ins, [ca.densify(o) for o in fn.call(ins)], fn.name_in(), fn.name_out())


def export_problem(ocp: Any, samples: list[dict[str, Any]], path: Path, *, name: str) -> dict[str, Any]:
    """Write the OCP (terms, model graph) and the runtime values of every sample to ``path`` (.npz)."""
    if ocp.form != "positional":
        raise ConfigurationError(f"{name}: only positional-form OCPs are exported to the peers, got {ocp.form!r}")
    f, h = ocp.model.to_casadi()
    f, h = _dense_out(f), _dense_out(h)
    import casadi as ca

    if h.n_out() and ocp.ny:
        u = ca.SX.sym("u", ocp.nu)
        if ca.depends_on(h(ca.SX.sym("x", ocp.nx), u, ca.SX.sym("d", ocp.nd)), u):
            raise ConfigurationError(f"{name}: outputs that depend on the input are not supported by the peer drivers")
    terms = []
    parts: dict[str, list[tuple[str, np.ndarray]]] = {}     # term -> (exported name, rows of its steps)
    for t in ocp.terms:
        e = t.expr
        # a term with per-step weights is exported as one term per distinct step weight (the drivers read one
        # weight per term)
        if t.step_weights is None:
            groups = [(t.name, np.arange(e.steps.size), 1.0)]
        else:
            groups = [(f"{t.name}#{j}", np.flatnonzero(t.step_weights == w), float(w))
                      for j, w in enumerate(np.unique(t.step_weights))]
        parts[t.name] = [(gn, rows) for gn, rows, _ in groups]
        for gn, rows, fac in groups:
            terms.append({"kind": t.kind, "name": gn, "Gx": e.Gx.tolist(), "Gu": e.Gu.tolist(), "Gy": e.Gy.tolist(),
                          "steps": [int(s) for s in e.steps[rows]], "m": int(e.m),
                          **{k: None if getattr(t, k) is None else (fac * np.asarray(getattr(t, k))).tolist()
                             for k in ("weight", "linear", "quadratic")}})
    stage_steps = [int(m) for m in np.asarray(getattr(ocp, "stage_steps", np.ones(ocp.N)), dtype=int)]
    spec = {"name": name, "N": ocp.N, "dt": ocp.dt, "nx": ocp.nx, "nu": ocp.nu, "nd": ocp.nd, "ny": ocp.ny,
            "stage_steps": stage_steps, "terms": terms, "R": None if ocp.R is None else ocp.R.tolist(),
            "rate_bounds": ocp.rate_lower is not None,
            "u_nominal": [float(s.nominal) for s in ocp.model.input_specs],
            "x_nominal": [float(s.nominal) for s in ocp.model.state_specs],
            "f": encode_function(f), "h": encode_function(h)}
    S = len(samples)
    arr: dict[str, list] = {k: [] for k in ("x0", "u_prev", "D", "u_lower", "u_upper", "du_lower", "du_upper")}
    per_term: dict[str, list] = {}
    for p in samples:
        rt, val = ocp.runtime(p), ocp.resolve(p)
        arr["x0"].append(rt["x0"])
        arr["u_prev"].append(rt["u_prev"])
        arr["D"].append(rt["D"])
        arr["u_lower"].append(val["u_lower"])
        arr["u_upper"].append(val["u_upper"])
        if "du_lower" in val:
            arr["du_lower"].append(val["du_lower"])
            arr["du_upper"].append(val["du_upper"])
        for tn, tv in val["terms"].items():
            for gn, rows in parts[tn]:
                for k, v in tv.items():
                    per_term.setdefault(f"{gn}.{k}", []).append(np.asarray(v)[rows])
    out = {k: np.asarray(v, dtype=float) for k, v in arr.items() if v}
    out.update({k: np.asarray(v, dtype=float) for k, v in per_term.items()})
    # reference values of f and h at a few recorded points: each driver checks its rebuilt graph against them
    idx = np.unique(np.linspace(0, S - 1, min(S, 5)).astype(int))
    cx, cu, cd = out["x0"][idx], np.clip(out["u_prev"][idx], out["u_lower"][idx, 0], out["u_upper"][idx, 0]), \
        out["D"][idx, 0]
    out["check_x"], out["check_u"], out["check_d"] = cx, cu, cd
    out["check_f"] = np.array([np.asarray(f(a, b, c)).reshape(-1) for a, b, c in zip(cx, cu, cd)])
    out["check_h"] = np.array([np.asarray(h(a, b, c)).reshape(-1) for a, b, c in zip(cx, cu, cd)])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, spec=np.array(json.dumps(spec)), **out)  # type: ignore[arg-type]  # numpy's stubs check **kwds against allow_pickle: bool; these are array names
    return spec


# ================================================================================================ record
def _copy_params(p: dict[str, Any]) -> dict[str, Any]:
    return {k: (np.array(v, dtype=float, copy=True) if isinstance(v, np.ndarray) else v) for k, v in p.items()}


def record_sequences(t0: float, t1: float, *, scenario: str = "C", model: Any = None, maps: Any = None,
                     airpath_options: dict[str, Any] | None = None
                     ) -> dict[str, Any]:
    """Run the hierarchical loop over WHTC ``[t0, t1]`` s and record the controllers' inputs.

    Scenario ``scenario``, rti + OSQP; recorded: the EMPC's measurements/references/OCP values and the
    feed-forward OCP values of every airpath step.
    """
    from ..control.airpath import AirpathMPC
    from ..cycles import load_cycle
    from ..engine.calibration import default_maps
    from ..sim.loop import run_closed_loop
    from ..sim.scenarios import load_scenario
    from ..studies.reproduce import EmissionHead, LoopSupervisor, default_rnn, make_supervisor

    model = model if model is not None else default_rnn()
    maps = maps if maps is not None else default_maps()
    cycle = load_cycle("whtc").excerpt(t0, t1)
    sc = load_scenario(scenario)
    # the paper's OCP (set-points into the RNN, 2 states) -- the one the peers' drivers transcribe; the loop's
    # default airpath-aware prediction (EMPCConfig.airpath_lag_s) adds two lag states
    emp = make_supervisor(sc, model, maps, airpath_lag_s=None)
    rec: dict[str, list] = {"empc_meas": [], "empc_refs": [], "empc_params": [], "ff_params": []}
    step = emp.step

    def rec_step(meas, refs):
        out = step(meas, refs)
        rec["empc_meas"].append(dict(meas))
        rec["empc_refs"].append({k: v for k, v in dict(refs or {}).items() if k in ("p_im_trg", "chi_trg")})
        rec["empc_params"].append(_copy_params(emp.ocp_params))
        return out

    emp.step = rec_step
    head = EmissionHead("fnn")
    sup = LoopSupervisor(emp, head, cycle, maps, dt=0.1)
    airpath = AirpathMPC(variant="qp", solver="osqp", **(airpath_options or {}))
    ff = getattr(airpath, "ff_mpc", None)      # the feed-forward LinearizedMPC (AirpathMPC composition)
    if ff is None or getattr(ff, "ocp", None) is not airpath.ocp_ff or not hasattr(ff, "last_params"):
        raise ConfigurationError("AirpathMPC: no feed-forward controller ff_mpc on ocp_ff with last_params found "
                                 "to record (the airpath's structure changed; update lmpc/bench/peers.py)")
    ff_step = ff.step

    def rec_ff(measurement, refs=None):
        out = ff_step(measurement, refs)
        rec["ff_params"].append(_copy_params(ff.last_params))     # the OCP values this solve used
        return out

    ff.step = rec_ff
    w0 = time.perf_counter()
    run_closed_loop(cycle, airpath, supervisor=sup, emissions=head, dt_supervisor=0.1, progress=False)
    return {**rec, "model": model, "maps": maps, "scenario": sc, "empc": emp, "airpath": airpath,
            "excerpt_s": [t0, t1], "record_wall_s": time.perf_counter() - w0}


# ================================================================================================ lmpc replays
def _stats(times: list[float], key: str = "step_us") -> dict[str, float]:
    a = np.asarray(times, dtype=float) * 1e6
    return {f"{key}_p50": float(np.percentile(a, 50)), f"{key}_p99": float(np.percentile(a, 99)),
            f"{key}_max": float(a.max())}


def replay_lmpc_empc(rec: dict[str, Any], variant: str, *, solver: str = "osqp", n: int | None = None
                     ) -> dict[str, Any]:
    """Replay the recorded EMPC sequence through a fresh :class:`EconomicMPC`; return moves, times, iterations.

    ``variant``, without the reachable-set projection of the applied move (not part of the OCP), the
    recorded previous input imposed at every step; the result also has the step phases.
    """
    from ..control.empc import EconomicMPC, EMPCConfig

    sc = rec["scenario"]
    over: dict[str, Any] = {"variant": variant} if variant == "ipopt" else {"variant": variant, "solver": solver}
    over["airpath_lag_s"] = None            # the recorded (paper's) OCP, see record_sequences
    if "reachable_set" in EMPCConfig.field_names():
        # the controller's projection of the applied set-points onto the airpath's reachable set is not part
        # of the OCP: off, so that the move (and the time) is the OCP's, as for the peers
        over["reachable_set"] = False
    if variant == "ipopt":
        over["ipopt_options"] = {"tol": 1e-6, "max_iter": 500}
    emp = EconomicMPC(rec["model"], rec["maps"], sc.empc_config(**over))
    P = rec["empc_params"][:n]
    moves, times, cpu, iters, statuses = [], [], [], [], []
    phases: dict[str, list] = {}
    for meas, refs, p in zip(rec["empc_meas"], rec["empc_refs"], P):
        emp.set_applied_input(p["u_prev"])      # the recorded previous input, the same for all
        t0, c0 = time.perf_counter(), time.thread_time()
        s = emp.step(meas, refs)
        times.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
        moves.append(np.asarray(s.u, dtype=float).copy())
        iters.append(s.iterations)
        statuses.append(s.status)
        for k, v in s.timings.items():
            phases.setdefault(k, []).append(v)
    q = emp.ocp_params
    if q is None:
        raise ConfigurationError("EMPC replay: the controller recorded no OCP parameters")
    for k in ("x0", "u_lo", "u_hi", "p_trg"):       # the replay reproduced the recorded OCP values
        if not np.allclose(q[k], P[-1][k], rtol=1e-12, atol=1e-12):
            raise ConfigurationError(f"EMPC replay: parameter {k!r} differs from the recorded one")
    st, counts = np.unique(statuses, return_counts=True)
    ph = {k: float(np.percentile(np.asarray(v) * 1e6, 50)) for k, v in phases.items() if k != "total"}
    return {"moves": np.asarray(moves), "times": times, "cpu": cpu, "iterations_mean": float(np.mean(iters)),
            "statuses": dict(zip(st.tolist(), counts.tolist())), "phases_us_p50": ph,
            "backend": "ipopt" if variant == "ipopt" else solver}


def replay_lmpc_airpath(rec: dict[str, Any], variant: str, *, solver: str = "osqp", n: int | None = None,
                        tol: str | float | None = None) -> dict[str, Any]:
    """Replay the recorded feed-forward sequence.

    ``rti`` = one QP per step (sparse transcription, exact
    Jacobians along the shifted plan every step, ``solver`` with the airpath's default options), ``ipopt``
    = :class:`~lmpc.nmpc.NMPC` (tol 1e-6, warm-started).  ``tol`` overrides the backend's tolerance (the
    airpath default is ``"low"``).
    """
    from ..control.airpath import default_solver_options
    from ..linearize import linearize, shift

    ap = rec["airpath"]
    ocp = ap.ocp_ff
    model = ocp.model
    P = rec["ff_params"][:n]
    m = np.asarray(getattr(ocp, "stage_steps", np.ones(ocp.N)), dtype=int)
    moves, times, cpu, iters, statuses = [], [], [], [], []
    phases: dict[str, list] = {"linearize": [], "update": [], "solve": []}
    if variant == "ipopt":
        from ..nmpc import NMPC

        nmpc = NMPC(ocp, tol=1e-6, max_iter=500, warm_start=True)
        for p in P:
            t0, c0 = time.perf_counter(), time.thread_time()
            sol = nmpc.solve(p)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            moves.append(np.asarray(sol.u[0], dtype=float).copy() if sol.u is not None else np.full(ocp.nu, np.nan))
            iters.append(sol.iterations)
            statuses.append(sol.status.value)
        phases = {}
    elif variant == "rti":
        from ..qp.backends import make_solver
        from ..qp.transcription import SparseTranscription

        tr = SparseTranscription(ocp, scaling=True)
        so = default_solver_options(solver)
        if tol is not None:
            so["tol"] = tol
        qs = make_solver(solver, **so)
        X: np.ndarray | None = None
        U: np.ndarray | None = None
        for p in P:
            t0, c0 = time.perf_counter(), time.thread_time()
            x0 = np.asarray(p["x0"], dtype=float)
            if X is None or U is None:
                X, U = np.tile(x0, (ocp.N + 1, 1)), np.tile(np.asarray(p["u_prev"], float), (ocp.N, 1))
            if np.all(m == 1):
                Xs, Us = shift(X, U, x0)
            else:
                from ..linearize import shift_grid

                Xs, Us = shift_grid(X, U, m, x0)
            t1 = time.perf_counter()
            lin_kw: dict[str, Any] = {} if np.all(m == 1) else {"stage_steps": m}
            lin = linearize(model, Xs, Us, np.asarray(p["d"], float), outputs=True, **lin_kw)
            t2 = time.perf_counter()
            qp = tr.update(lin, p)
            if not qs.is_setup:
                qs.setup(qp)
            else:
                qs.update(qp)
            t3 = time.perf_counter()
            qsol = qs.solve()
            out = tr.solution(qsol)
            t4 = time.perf_counter()
            ou, ox = out.u, out.x
            if ou is not None and ox is not None and np.all(np.isfinite(ou)):
                X, U = ox, ou
                u_first = ou[0]
            else:
                u_first = Us[0]
            u0 = np.clip(u_first, ocp.input_lower if np.ndim(ocp.input_lower) == 1 else -np.inf,
                         ocp.input_upper if np.ndim(ocp.input_upper) == 1 else np.inf)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
            phases["linearize"].append(t2 - t1)
            phases["update"].append(t3 - t2)
            phases["solve"].append(t4 - t3)
            moves.append(np.asarray(u0, dtype=float).copy())
            iters.append(qsol.iterations)
            statuses.append(qsol.status.value)
    else:
        raise ConfigurationError(f"airpath replay: variant must be 'rti' or 'ipopt', got {variant!r}")
    st, counts = np.unique(statuses, return_counts=True)
    return {"moves": np.asarray(moves), "times": times, "cpu": cpu, "iterations_mean": float(np.mean(iters)),
            "statuses": dict(zip(st.tolist(), counts.tolist())),
            "phases_us_p50": {k: float(np.percentile(np.asarray(v) * 1e6, 50)) for k, v in phases.items()},
            "backend": "ipopt" if variant == "ipopt" else solver}


def move_errors(moves: np.ndarray, ref: np.ndarray, nominal: np.ndarray) -> dict[str, float]:
    """First-move deviation from the reference per step, max over inputs in nominal units: max and median."""
    moves, ref = np.asarray(moves, float), np.asarray(ref, float)
    n = min(len(moves), len(ref))
    with np.errstate(invalid="ignore"):
        e = np.max(np.abs(moves[:n] - ref[:n]) / np.asarray(nominal, float), axis=1)
        e = np.where(np.isfinite(e), e, np.inf)
        return {"move_err_vs_ipopt": float(np.max(e)), "move_err_vs_ipopt_p50": float(np.median(e)),
                "move_err_vs_ipopt_p99": float(np.percentile(e, 99))}


# ================================================================================================ peers
def peers_root() -> Path:
    """Where the peers' virtual environments live (``LMPC_PEERS_DIR``, default ``~/.cache/lmpc/peers``)."""
    return Path(os.environ.get("LMPC_PEERS_DIR", str(Path.home() / ".cache" / "lmpc" / "peers")))


def peer_python(tool: str) -> Path | None:
    """Return the interpreter of a peer's environment, or ``None`` when the environment is absent."""
    p = peers_root() / tool / "bin" / "python"
    return p if p.is_file() else None


def run_peer(tool: str, problem: Path, *, cpu: int, work: Path, timeout: float = 3600.0,
             max_steps: int | None = None) -> dict[str, Any]:
    """Run ``bench/peers/<tool>_driver.py`` in the tool's environment; its last stdout line is JSON."""
    py = peer_python(tool)
    if py is None:
        return {"skipped": f"{tool}: environment absent ({peers_root() / tool}); create it with "
                           f"bench/peers/make_envs.sh or `lmpc bench peers -- --make-envs`"}
    driver = PEERS_DIR / f"{tool}_driver.py"
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    cmd = [str(py), str(driver), "--problem", str(problem), "--cpu", str(cpu), "--work", str(work)]
    if max_steps:
        cmd += ["--max-steps", str(int(max_steps))]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=timeout)
    lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
    if r.returncode != 0 or not lines:
        tail = (r.stderr or r.stdout).strip().splitlines()[-15:]
        return {"error": f"{tool} driver failed (exit {r.returncode}): " + " | ".join(tail)}
    out = json.loads(lines[-1])
    out["driver_wall_s"] = time.perf_counter() - t0
    return out


def make_envs() -> int:
    return subprocess.call(["bash", str(PEERS_DIR / "make_envs.sh")])


# ================================================================================================ main
def _row(problem: str, tool: str, variant: str, res: dict[str, Any], ref: np.ndarray | None,
         nominal: np.ndarray) -> dict[str, Any]:
    row: dict[str, Any] = {"problem": problem, "tool": tool, "variant": variant}
    if "times" in res:
        row.update(_stats(res["times"]))
        row.update(_stats(res["cpu"], "step_cpu_us"))
    else:
        row.update({k: res[k] for k in ("step_us_p50", "step_us_p99", "step_us_max", "step_cpu_us_p50",
                                        "step_cpu_us_p99", "step_cpu_us_max")})
    for k in ("solver_us_p50", "solver_us_p99", "iterations_mean", "qp_iterations_mean", "statuses", "phases_us_p50", "backend",
              "build_s", "model_check_rel_err", "version", "options"):
        if k in res:
            row[k] = res[k]
    if ref is not None:
        row.update(move_errors(np.asarray(res["moves"]), ref, nominal))
    return row


def run(excerpt: tuple[float, float] = (1200.0, 1220.0), *, airpath_steps: int = 500, empc_steps: int | None = None,
        dompc_airpath_steps: int = 100, problems=PROBLEMS, tools=TOOLS, cpu: int = 0, out_dir: str | Path = "out/peers",
        docs: bool = False, airpath_uniform: bool = False) -> dict[str, Any]:
    """Record, replay in lmpc and the peers, and return the benchmark's JSON object (also written to ``out_dir``).

    The options are those of :func:`main`; ``out_dir`` receives the problem files, ``peers.json``, ``step_times.json``
    and ``moves.json``; ``docs`` rewrites docs/peers.md and its figure.
    """
    from ..io import machine_info, package_versions, pinned_to_core

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load_start = _load_average()
    with pinned_to_core(cpu):
        t_all = time.perf_counter()
        rec = record_sequences(*excerpt,
                               airpath_options={"ff_stage_steps": None} if airpath_uniform else None)
        rows, skipped, dists, moves_all = [], {}, {}, {}
        for prob in problems:
            n = empc_steps if prob == "empc" else airpath_steps
            ocp = rec["empc"].ocp if prob == "empc" else rec["airpath"].ocp_ff
            samples = rec["empc_params"][:n] if prob == "empc" else rec["ff_params"][:n]
            nominal = np.array([s.nominal for s in ocp.model.input_specs])
            replay: Callable[..., dict[str, Any]] = replay_lmpc_empc if prob == "empc" else replay_lmpc_airpath
            ref_res = replay(rec, "ipopt", n=n)
            ref = ref_res["moves"]
            results: list[tuple[str, str, dict]] = [("lmpc", "ipopt", ref_res)]
            if "lmpc" in tools:
                results.insert(0, ("lmpc", "rti", replay(rec, "rti", n=n)))
                if prob == "empc":
                    results.insert(1, ("lmpc", "sqp", replay(rec, "sqp", n=n)))
                else:        # the same RTI with OSQP at tol "high": how much of the move error is the QP tolerance
                    results.insert(1, ("lmpc", "rti-tol-high", replay(rec, "rti", n=n, tol="high")))
            pfile = out_dir / f"problem_{prob}.npz"
            export_problem(ocp, samples, pfile, name=prob)
            for tool in ("acados", "dompc"):
                if tool not in tools:
                    continue
                cap = dompc_airpath_steps if (tool, prob) == ("dompc", "airpath") else None
                res = run_peer(tool, pfile, cpu=cpu, work=(out_dir / f"{tool}_{prob}").resolve(), max_steps=cap)
                if "skipped" in res or "error" in res:
                    skipped[f"{prob}/{tool}"] = res.get("skipped") or res.get("error")
                    continue
                for v in res["variants"]:
                    if "skipped" in v or "error" in v:
                        skipped[f"{prob}/{tool}/{v['variant']}"] = v.get("skipped") or v.get("error")
                        continue
                    results.append((tool, v["variant"], v))
            acados_rti = next((r for t, v, r in results if t == "acados" and v == "SQP_RTI"), None)
            acados_p50 = acados_cpu = None
            if acados_rti is not None:
                acados_p50, acados_cpu = acados_rti["step_us_p50"], acados_rti["step_cpu_us_p50"]
            for tool, variant, res in results:
                row = _row(prob, tool, variant, res, ref, nominal)
                row["samples"] = len(res["moves"])
                if tool == "lmpc":
                    row["ratio_to_acados_rti"] = None if acados_p50 is None else row["step_us_p50"] / acados_p50
                    row["ratio_to_acados_rti_cpu"] = None if acados_cpu is None else \
                        row["step_cpu_us_p50"] / acados_cpu
                rows.append(row)
                moves_all[f"{prob}/{tool}/{variant}"] = np.asarray(res["moves"], dtype=float).tolist()
                dists[f"{prob}/{tool}/{variant}"] = (np.asarray(res["cpu"]) * 1e6).tolist() if "cpu" in res \
                    else res.get("step_cpu_us_all", [])
    goals = _goals(rows)
    out = {"benchmark": "peers", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "excerpt_s": list(excerpt), "cpu": cpu,
           "airpath_stage_steps": [int(m) for m in getattr(rec["airpath"].ocp_ff, "stage_steps", [])],
           "empc_samples": len(rec["empc_params"][:empc_steps]),
           "airpath_samples": len(rec["ff_params"][:airpath_steps]),
           "airpath_N": rec["airpath"].ocp_ff.N, "empc_N": rec["empc"].ocp.N,
           "rows": rows, "skipped": skipped, "goals": goals, "record_wall_s": rec["record_wall_s"],
           "wall_s": time.perf_counter() - t_all, "load_average_start": load_start, "load_average_end": _load_average(),
           "machine": machine_info(), "versions": package_versions()}
    (out_dir / "peers.json").write_text(json.dumps(out, indent=2, default=float))
    (out_dir / "step_times.json").write_text(json.dumps(dists))
    (out_dir / "moves.json").write_text(json.dumps(moves_all))
    if docs:
        from ..studies.peers_report import write_docs

        write_docs(out, dists, REPO / "docs")
    return out


def _load_average() -> list[float] | None:
    """Return the machine's 1/5/15-min load averages (``uptime``), or ``None`` where the OS has none."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv``, run :func:`run` and print its JSON."""
    ap = argparse.ArgumentParser(prog="lmpc bench peers", description=__doc__.split("\n\n")[0])
    ap.add_argument("--excerpt", type=float, nargs=2, default=(1200.0, 1220.0), metavar=("T0", "T1"),
                    help="WHTC excerpt [s] of the recorded closed-loop run (default 1200-1220 s)")
    ap.add_argument("--airpath-steps", type=int, default=500,
                    help="replay the first this many feed-forward solves (default 500 = 10 s)")
    ap.add_argument("--empc-steps", type=int, default=None, help="replay the first this many EMPC steps (all)")
    ap.add_argument("--dompc-airpath-steps", type=int, default=100,
                    help="do-mpc replays only the first this many feed-forward steps (IPOPT on the expanded grid "
                         "takes ~1 s per step; default 100; the move error is over those steps)")
    ap.add_argument("--problems", nargs="+", default=list(PROBLEMS), choices=PROBLEMS)
    ap.add_argument("--tools", nargs="+", default=list(TOOLS), choices=TOOLS)
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: no pinning)")
    ap.add_argument("--out", default="out/peers", help="folder for the problem files and peers.json")
    ap.add_argument("--docs", action="store_true", help="rewrite docs/peers.md and docs/img/peers_steps.png")
    ap.add_argument("--make-envs", action="store_true", help="create the peers' environments first")
    ap.add_argument("--airpath-uniform", action="store_true",
                    help="record with a uniform feed-forward grid (AirpathMPC(ff_stage_steps=None)) instead of the "
                         "controller's default grid")
    a = ap.parse_args(argv)
    if a.make_envs and make_envs() != 0:
        raise SystemExit("bench/peers/make_envs.sh failed")
    out = run(tuple(a.excerpt), airpath_steps=a.airpath_steps, empc_steps=a.empc_steps,
              dompc_airpath_steps=a.dompc_airpath_steps, problems=a.problems, tools=a.tools, cpu=a.cpu,
              out_dir=a.out, docs=a.docs, airpath_uniform=a.airpath_uniform)
    print(json.dumps(out, indent=2, default=float))
    return 0


def _goals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    def get(problem, tool, variant):
        return next((r for r in rows if (r["problem"], r["tool"], r["variant"]) == (problem, tool, variant)), None)

    g: dict[str, Any] = {}
    for prob in PROBLEMS:
        lm, ac, dm = get(prob, "lmpc", "rti"), get(prob, "acados", "SQP_RTI"), get(prob, "dompc", "ipopt")
        if lm is None:
            continue
        if ac is not None:
            for key, tag in (("step_cpu_us_p50", "cpu"), ("step_us_p50", "wall")):
                r = lm[key] / ac[key]
                g[f"{prob}_rti_over_acados_rti_{tag}"] = {"value": r, "goal": "<= 1.0", "met": r <= 1.0}
            g[f"{prob}_move_err_lmpc_rti_vs_acados_rti"] = {
                "value": [lm["move_err_vs_ipopt"], ac["move_err_vs_ipopt"]], "goal": "lmpc <= acados",
                "met": lm["move_err_vs_ipopt"] <= ac["move_err_vs_ipopt"]}
        if dm is not None and prob == "empc":
            for key, tag in (("step_cpu_us_p50", "cpu"), ("step_us_p50", "wall")):
                r = dm[key] / lm[key]
                g[f"{prob}_dompc_over_rti_{tag}"] = {"value": r, "goal": ">= 30", "met": r >= 30}
    return g


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
