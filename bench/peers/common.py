"""Shared by the peer drivers (acados, do-mpc): read the problem file written by ``lmpc bench peers``.

This file runs inside the peers' own virtual environments (numpy + the peer's CasADi only; no lmpc import).
The problem file (``.npz``) holds

* ``spec`` -- a JSON string: horizon ``N``, dimensions, the OCP terms (kind, coefficient matrices, weights,
  steps), the rate penalty ``R``, the nominal input magnitudes and the two model functions ``f(x, u, d)``,
  ``h(x, u, d)`` as CasADi SX instruction lists (operation names, work-vector registers, constants), so a
  peer with another CasADi version rebuilds exactly the same expression graph;
* per replay sample ``s`` the runtime values: ``x0`` (S, nx), ``u_prev`` (S, nu), ``D`` (S, N, nd),
  ``u_lower``/``u_upper`` (S, N, nu), ``du_lower``/``du_upper`` (S, N, nu) when rate bounds exist, and per
  term ``<name>.const`` (S, K, m), ``<name>.lower``/``<name>.upper`` (S, K, m) for bounds and soft bounds
  (K = len(steps)).

Stage convention (as in ``lmpc.ocp``): step ``k = 0..N``, ``z_k = (x_k, u_min(k,N-1), y_k)``,
``y_k = h(x_k, u_min(k,N-1), d_min(k,N-1))``; a term adds ``e_k = Gx x_k + Gu u_k + Gy y_k + g_k`` at its
steps.  The drivers augment the state with the previous input, ``xa = [x; u_prev]``, so that the rate
penalty, the rate bounds and ``u_N := u_{N-1}`` are functions of one stage.
"""

from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

BIG = 1e5          # a "no bound" value for one-sided general constraints


def pin_cpu(cpu: int) -> None:
    if cpu >= 0 and hasattr(os, "sched_setaffinity"):
        try:
            os.sched_setaffinity(0, {cpu})
        except OSError as e:  # pragma: no cover - not allowed here
            print(f"warning: could not pin to cpu {cpu}: {e}", file=sys.stderr)


def decode_function(spec: dict, name: str):
    """The CasADi ``Function`` of an instruction list written by ``lmpc.bench.peers.encode_function``."""
    import casadi as ca

    ins = [ca.SX.sym(n, int(s)) for n, s in zip(spec["names_in"], spec["sizes_in"])]
    outs = [[ca.SX(0)] * int(s) for s in spec["sizes_out"]]
    w: dict[int, object] = {}
    for op, a, o, c in spec["instructions"]:
        if op == "OP_INPUT":
            w[o[0]] = ins[a[0]][a[1]]
        elif op == "OP_OUTPUT":
            outs[o[0]][o[1]] = w[a[0]]
        elif op == "OP_CONST":
            w[o[0]] = ca.SX(c)
        elif op == "OP_PARAMETER":
            raise ValueError(f"{name}: free parameters are not supported")
        else:
            code = getattr(ca, op, None)
            if code is None:
                raise ValueError(f"{name}: CasADi {ca.__version__} has no operation {op}")
            if len(a) == 1:
                w[o[0]] = ca.SX.unary(code, w[a[0]])
            elif len(a) == 2:
                w[o[0]] = ca.SX.binary(code, w[a[0]], w[a[1]])
            else:
                raise ValueError(f"{name}: operation {op} with {len(a)} arguments is not supported")
    return ca.Function(name, ins, [ca.vertcat(*col) for col in outs], spec["names_in"], spec["names_out"])


def load_problem(path: str) -> dict:
    z = np.load(path, allow_pickle=False)
    spec = json.loads(str(z["spec"]))
    data = {k: np.asarray(z[k]) for k in z.files if k != "spec"}
    for t in spec["terms"]:
        for k in ("Gx", "Gu", "Gy", "weight"):
            if t.get(k) is not None:
                t[k] = np.asarray(t[k], dtype=float)
        t["steps"] = [int(s) for s in t["steps"]]
    spec["R"] = None if spec.get("R") is None else np.asarray(spec["R"], dtype=float)
    return {"spec": spec, "data": data, "S": int(data["x0"].shape[0])}


def check_functions(prob: dict, f, h, atol: float = 1e-9) -> float:
    """Largest relative deviation of the rebuilt ``f``, ``h`` from the reference values in the file."""
    d = prob["data"]
    if "check_x" not in d:
        return 0.0
    err = 0.0
    for i in range(d["check_x"].shape[0]):
        x, u, dd = d["check_x"][i], d["check_u"][i], d["check_d"][i]
        fv = np.asarray(f(x, u, dd)).reshape(-1)
        hv = np.asarray(h(x, u, dd)).reshape(-1)
        for got, ref in ((fv, d["check_f"][i]), (hv, d["check_h"][i])):
            err = max(err, float(np.max(np.abs(got - ref) / (np.abs(ref) + 1e-6))))
    return err


def term_value(t: dict, x, u, y, g):
    """``Gx x + Gu u + Gy y + g`` for CasADi or numpy column vectors."""
    import casadi as ca

    e = ca.mtimes(ca.DM(t["Gx"]), x) + ca.mtimes(ca.DM(t["Gu"]), u)
    if t["Gy"].size and np.any(t["Gy"] != 0):
        e = e + ca.mtimes(ca.DM(t["Gy"]), y)
    return e + g


def psd_sqrt(W: np.ndarray) -> np.ndarray:
    """``L`` with ``L.T @ L == W`` for a symmetric PSD ``W``."""
    ev, V = np.linalg.eigh(0.5 * (W + W.T))
    return (V * np.sqrt(np.maximum(ev, 0.0))).T


def percentiles(t_s: list[float], key: str = "step_us") -> dict:
    """``<key>_p50``, ``_p99``, ``_max`` [µs] of times in seconds."""
    a = np.asarray(t_s, dtype=float) * 1e6
    if a.size == 0:
        return {f"{key}_p50": None, f"{key}_p99": None, f"{key}_max": None}
    return {f"{key}_p50": float(np.percentile(a, 50)), f"{key}_p99": float(np.percentile(a, 99)),
            f"{key}_max": float(a.max())}


def emit(obj: dict) -> None:
    """Print one JSON object on the last line of stdout (the harness reads that line)."""
    sys.stdout.flush()
    print("\n" + json.dumps(obj, default=float))


class Timer:
    def __init__(self) -> None:
        self.t = []

    def __enter__(self):
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *a):
        self.t.append(time.perf_counter() - self.t0)


def expand_grid(prob: dict) -> dict:
    """A problem on a non-uniform grid (``stage_steps``) written on the uniform model-step grid: stage ``k``
    of ``m_k`` steps becomes ``m_k`` fine stages with the input held (rate bounds ``0`` inside a stage), the
    terms at the fine indices of the stage boundaries.  The same OCP: its variables are the boundary states,
    the intermediate states are the model applied step by step with the input held."""
    spec, data = prob["spec"], prob["data"]
    m = np.asarray(spec["stage_steps"], dtype=int)
    if np.all(m == 1):
        return prob
    N, nu = spec["N"], spec["nu"]
    tb = np.concatenate([[0], np.cumsum(m)])
    Nf = int(tb[-1])
    rep = np.repeat(np.arange(N), m)                   # coarse stage of each fine stage
    start = np.zeros(Nf, bool)
    start[tb[:-1]] = True
    S = prob["S"]
    sp = dict(spec)
    sp["N"], sp["stage_steps"], sp["rate_bounds"] = Nf, [1] * Nf, True
    sp["terms"] = [dict(t, steps=[int(tb[k]) for k in t["steps"]]) for t in spec["terms"]]
    d = dict(data)
    for k in ("D", "u_lower", "u_upper"):
        d[k] = data[k][:, rep]
    lo = np.zeros((S, Nf, nu))
    hi = np.zeros((S, Nf, nu))
    if spec["rate_bounds"]:
        lo[:, start], hi[:, start] = data["du_lower"], data["du_upper"]
    else:
        lo[:, start], hi[:, start] = -np.inf, np.inf
    d["du_lower"], d["du_upper"] = lo, hi
    return {"spec": sp, "data": d, "S": S, "coarse_N": N}
