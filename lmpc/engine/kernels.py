r"""The compiled kernels of the engine plant.

The RK4 step (one, or chunks of steps with a per-step input array) as CasADi functions compiled to C with gcc
(cached in ``$LMPC_CACHE_DIR`` or ``~/.cache/lmpc``; CasADi's VM when there is no compiler), called through
``Function.buffer()`` on preallocated arrays, plus the input saturation and the initial state both the plant
and the steady-state solver use.

This is the floor below :mod:`lmpc.engine.plant` and :mod:`lmpc.engine.steady` (which both import it), so
the two do not import each other's internals; :mod:`lmpc.engine.plant` re-exports these names.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..errors import ConfigurationError
from .model import (
    INPUT_LIMITS,
    INPUT_NAMES,
    NU,
    NX,
    OUTPUT_NAMES,
    casadi_ops,
    engine_rhs,
    rk4_expr,
    state_limits,
    symbolic_params,
)
from .params import DEFAULT_PARAMS, EngineParams

__all__ = ["CHUNKS", "COMPILE_ERRORS", "Buffered", "Kernels", "cache_dir", "compile_casadi", "initial_state",
           "kernels", "saturate_inputs"]

# ===================================================================================================
# compiled kernels
# ===================================================================================================
#: chunk sizes of the accumulated RK4 kernels (a call of n steps is split greedily into these)
CHUNKS: tuple[int, ...] = (200, 20, 4)
_LOCK = threading.Lock()
_KERNELS: dict[tuple, Kernels] = {}


def cache_dir() -> Path:
    """Folder of the compiled kernels: ``$LMPC_CACHE_DIR`` or ``~/.cache/lmpc``."""
    d = os.environ.get("LMPC_CACHE_DIR")
    return Path(d) if d else Path.home() / ".cache" / "lmpc"


def _build_functions(params: EngineParams) -> list:
    import casadi as ca

    P, p = symbolic_params(params, "SX")
    ops = casadi_ops()
    xs = ca.SX.sym("x", NX)
    us = ca.SX.sym("u", NU)
    h = ca.SX.sym("h")
    xdot, out = engine_rhs(xs, us, p, ops)
    y = ca.densify(ca.vertcat(*[out[n] for n in OUTPUT_NAMES]))
    xdot = ca.densify(xdot)
    rhs_out = ca.Function("lmpc_rhs_out", [xs, us, P], [xdot, y], ["x", "u", "P"], ["xdot", "y"])
    f = ca.Function("f", [xs, us, P], [xdot])
    lo, hi = state_limits(params)
    lo = np.where(np.isfinite(lo), lo, -1e300)
    hi = np.where(np.isfinite(hi), hi, 1e300)
    xn = ca.densify(rk4_expr(lambda a, b: f(a, b, P), xs, us, h, 1, lo, hi))
    rk4_1 = ca.Function("lmpc_rk4_1", [xs, us, h, P], [xn], ["x", "u", "h", "P"], ["x_next"])
    funcs = [rhs_out, rk4_1]
    for K in CHUNKS:
        acc = rk4_1.mapaccum("acc", K, [0], [0])
        x0 = ca.MX.sym("x", NX)
        U = ca.MX.sym("U", NU, K)
        hm = ca.MX.sym("h")
        Pm = ca.MX.sym("P", P.shape[0])
        X = acc(x0, U, ca.repmat(hm, 1, K), ca.repmat(Pm, 1, K))
        funcs.append(ca.Function(f"lmpc_rk4_acc{K}", [x0, U, hm, Pm], [X], ["x", "U", "h", "P"], ["X"]))
    # steady state: the 5 gas/turbo states, actuator positions at the (saturated) commands
    z = ca.SX.sym("z", 5)
    u_egr = ca.fmin(ca.fmax(us[1], 0.0), 100.0)
    u_vgt = ca.fmin(ca.fmax(us[2], 20.0), 100.0)
    fz, _ = engine_rhs(ca.vertcat(z, u_egr, u_egr, u_vgt), us, p, ops)
    fz = fz[:5]
    funcs.append(ca.Function("lmpc_ss_res", [z, us, P], [ca.densify(fz), ca.densify(ca.jacobian(fz, z))], ["z", "u", "P"],
                             ["f", "J"]))
    return funcs


#: what a failing C compilation raises (callers then keep the CasADi VM functions)
COMPILE_ERRORS = (OSError, subprocess.CalledProcessError, RuntimeError)


def compile_casadi(funcs: list, stem: str, opt: str = "-O2") -> tuple[list, float]:
    """Compile the CasADi functions ``funcs`` to C once and return them as ``casadi.external`` functions.

    C is generated for ``funcs`` and compiled with ``$CC`` (default gcc) into the kernel cache
    (:func:`cache_dir`, keyed by a content hash; written atomically, safe across processes).  Returns the
    ``casadi.external`` functions and the compile time [s] (0 when cached).

    Raises one of :data:`COMPILE_ERRORS` when the compiler fails.
    """
    import casadi as ca

    cg = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
    for fn in funcs:
        cg.add(fn)
    with tempfile.TemporaryDirectory() as tmp:
        cg.generate(tmp + os.sep)
        src = Path(tmp, f"{stem}.c").read_text()
    key = hashlib.sha256((ca.CasadiMeta.version() + opt + src).encode()).hexdigest()[:16]
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    so = d / f"{stem}_{key}.so"
    compile_s = 0.0
    if not so.exists():
        t0 = time.perf_counter()
        tag = f"{os.getpid()}_{threading.get_ident()}"
        c_path, tmp_so = d / f".{stem}_{key}.{tag}.c", d / f".{stem}_{key}.{tag}.so"
        c_path.write_text(src)
        try:
            subprocess.run([os.environ.get("CC", "gcc"), opt, "-fPIC", "-shared", str(c_path), "-o", str(tmp_so),
                            "-lm"], check=True, capture_output=True)
            os.replace(tmp_so, so)
        finally:
            c_path.unlink(missing_ok=True)
            tmp_so.unlink(missing_ok=True)
        compile_s = time.perf_counter() - t0
    return [ca.external(fn.name(), str(so)) for fn in funcs], compile_s


class Kernels:
    """CasADi functions of one structural flag set, compiled when possible.

    ``f[name]`` for ``name`` in ``rhs_out(x, u, P) -> (xdot, y)``, ``rk4_1(x, u, h, P) -> x_next``,
    ``rk4_acc{K}(x, U[4xK], h, P) -> X[8xK]`` (K in :data:`CHUNKS`) and
    ``ss_res(z[5], u, P) -> (f[5], J[5x5])`` (gas/turbo states with the actuators at the commands).
    The parameters are the input ``P = params.vector()``, so one library serves all parameter values.
    """

    def __init__(self, params: EngineParams, codegen: bool | None = None) -> None:
        funcs = _build_functions(params)
        self.compiled = False
        self.compile_s = 0.0
        want = codegen if codegen is not None else os.environ.get("LMPC_CODEGEN", "1") != "0"
        if want and shutil.which(os.environ.get("CC", "gcc")):
            try:
                funcs, self.compile_s = compile_casadi(funcs, "lmpc_engine")
                self.compiled = True
            except COMPILE_ERRORS:  # pragma: no cover
                pass  # compiler problem: keep the VM functions
        self.f = {fn.name()[len("lmpc_"):]: fn for fn in funcs}


def kernels(params: EngineParams = DEFAULT_PARAMS, codegen: bool | None = None) -> Kernels:
    """Return the :class:`Kernels` for the structural flags of ``params`` (built once per process)."""
    key = (params.flags, codegen)
    with _LOCK:
        k = _KERNELS.get(key)
        if k is None:
            k = Kernels(params, codegen)
            _KERNELS[key] = k
    return k


class Buffered:
    """A CasADi function bound to preallocated float64 arrays through ``Function.buffer()``.

    CasADi matrices are column-major, so an ``(n, m)`` CasADi matrix is a C-ordered NumPy array of
    shape ``(m, n)``.  Calling :attr:`call` evaluates in place (no allocation, ~0.1 us overhead).
    """

    def __init__(self, fn, args: list[np.ndarray], res: list[np.ndarray]) -> None:
        self.fn = fn
        self.args = args
        self.res = res
        self.buf, self.call = fn.buffer()
        for i, a in enumerate(args):
            self.buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
        for i, r in enumerate(res):
            self.buf.set_res(i, memoryview(r))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12


# ===================================================================================================
# the plant
# ===================================================================================================
def saturate_inputs(u_delta: float, u_egr: float, u_vgt: float, n_e: float) -> tuple[float, ...]:
    """Input saturation of spec section 3.1; raises :class:`ConfigurationError` on non-finite values."""
    vals = (u_delta, u_egr, u_vgt, n_e)
    out = []
    for name, v, (lo, hi) in zip(INPUT_NAMES, vals, INPUT_LIMITS):
        v = float(v)
        if not math.isfinite(v):
            raise ConfigurationError(f"plant input {name}: expected a finite number, got {v!r}")
        out.append(lo if v < lo else hi if v > hi else v)
    return tuple(out)


def initial_state(u_delta: float, u_egr: float, u_vgt: float, n_e: float,
                  params: EngineParams = DEFAULT_PARAMS) -> np.ndarray:
    """Recommended initial state of spec section 2.1 for the given commands.

    ``p_im = p_im_Init``, ``p_em = p_em_Init``, ``X_Oim = X_Oem = X_Oc``, ``omega_t = omega_t_Init`` and
    the actuator states at the (saturated) commands.
    """
    _, ue, uv, _ = saturate_inputs(u_delta, u_egr, u_vgt, n_e)
    p = params
    return np.array([p.p_im_Init, p.p_em_Init, p.X_Oc, p.X_Oc, p.omega_t_Init, ue, ue, uv], dtype=float)
