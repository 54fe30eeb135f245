r"""The discrete-time model protocol and two generic implementations.

A model is a map

.. math::

    x_{k+1} = f(x_k, u_k, d_k), \qquad y_k = h(x_k, u_k, d_k),

with state :math:`x \in \mathbb{R}^{n_x}`, input :math:`u \in \mathbb{R}^{n_u}`, measured disturbance
:math:`d \in \mathbb{R}^{n_d}` and output :math:`y \in \mathbb{R}^{n_y}`.  Every model can be evaluated

* numerically, one step at a time (:meth:`DiscreteModel.step`, :meth:`DiscreteModel.output`),
* numerically and **batched** along a trajectory with its Jacobians
  (:meth:`DiscreteModel.jacobians`, :meth:`DiscreteModel.output_jacobians`), which is what the
  successive linearization calls every control step, and
* symbolically (:meth:`DiscreteModel.to_casadi`), which is what the IPOPT reference uses.

Batched arrays are time-major: ``X`` has shape ``(N, nx)``, ``U`` ``(N, nu)``, ``D`` ``(N, nd)``; the
Jacobians are ``A = df/dx`` of shape ``(N, nx, nx)``, ``B = df/du`` ``(N, nx, nu)``, ``E = df/dd``
``(N, nx, nd)``.

``casadi`` is imported lazily (inside :class:`CasadiModel` and ``to_casadi``), so importing this module
is light.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .errors import ConfigurationError, DimensionError
from .signals import SignalSpec

__all__ = ["BufferedFunction", "CasadiModel", "DiscreteModel", "InputLagModel", "LinearModel", "default_specs",
           "as_batch"]


@runtime_checkable
class DiscreteModel(Protocol):
    """Protocol of a discrete-time model :math:`x^+ = f(x,u,d)`, :math:`y = h(x,u,d)`.

    Attributes
    ----------
    nx, nu, nd, ny : int
        Dimensions of state, input, measured disturbance and output (``nd`` and ``ny`` may be 0).
    state_specs, input_specs, disturbance_specs, output_specs : tuple of SignalSpec
        Names, units and nominal magnitudes (the nominal values are used to scale QPs).
    """

    nx: int
    nu: int
    nd: int
    ny: int
    state_specs: tuple[SignalSpec, ...]
    input_specs: tuple[SignalSpec, ...]
    disturbance_specs: tuple[SignalSpec, ...]
    output_specs: tuple[SignalSpec, ...]

    def step(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """One step ``f(x, u, d)`` for vectors; returns shape ``(nx,)``."""
        ...

    def output(self, x: np.ndarray, u: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """``h(x, u, d)`` for vectors; returns shape ``(ny,)``."""
        ...

    def jacobians(self, X: np.ndarray, U: np.ndarray, D: np.ndarray | None = None):
        """Batched ``(F, A, B, E)``: ``F[k] = f(X[k], U[k], D[k])`` and its Jacobians.

        Shapes ``(N, nx)``, ``(N, nx, nx)``, ``(N, nx, nu)``, ``(N, nx, nd)``.  A model may return only
        ``(F, A, B)``; :func:`lmpc.linearize.linearize` then differentiates ``d`` by finite differences.
        """
        ...

    def output_jacobians(self, X: np.ndarray, U: np.ndarray, D: np.ndarray | None = None):
        """Batched ``(Y, Cx, Cu, Cd)`` of ``h``: shapes ``(N, ny)``, ``(N, ny, nx)``, ``(N, ny, nu)``, ``(N, ny, nd)``."""
        ...

    def to_casadi(self) -> tuple[Any, Any]:
        """Symbolic ``(f, h)`` as ``casadi.Function`` objects of ``(x, u, d)``."""
        ...


def default_specs(prefix: str, n: int) -> tuple[SignalSpec, ...]:
    """``(prefix0, prefix1, ...)`` with unit ``-`` and nominal 1."""
    return tuple(SignalSpec(f"{prefix}{i}", "-", 1.0) for i in range(n))


def _check_specs(specs, n: int, prefix: str, what: str) -> tuple[SignalSpec, ...]:
    if specs is None:
        return default_specs(prefix, n)
    specs = tuple(specs)
    if len(specs) != n:
        raise DimensionError(f"{what} must have {n} entries, got {len(specs)}")
    for s in specs:
        if not isinstance(s, SignalSpec):
            raise ConfigurationError(f"{what} must hold SignalSpec objects, got {type(s).__name__}")
        if not (np.isfinite(s.nominal) and s.nominal > 0):
            raise ConfigurationError(f"{what}: nominal of {s.name!r} must be finite and > 0, got {s.nominal}")
    return specs


def as_batch(Z: Any, n: int, N: int | None, name: str) -> np.ndarray:
    """``Z`` as a float array of shape ``(N, n)``; a vector of length ``n`` is broadcast when ``N`` is given."""
    Z = np.asarray(Z, dtype=float)
    if n == 0 and N is not None and Z.size == 0:
        return np.zeros((N, 0))
    if Z.ndim == 1 and N is not None and Z.shape == (n,):
        return np.broadcast_to(Z, (N, n))
    if Z.ndim != 2 or Z.shape[1] != n or (N is not None and Z.shape[0] != N):
        exp = f"({N if N is not None else 'N'}, {n})"
        raise DimensionError(f"{name} must have shape {exp}, got {Z.shape}")
    return Z


def _vec(v: Any, n: int, name: str) -> np.ndarray:
    if v is None:
        if n == 0:
            return np.zeros(0)
        raise DimensionError(f"{name} is required (length {n}), got None")
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise DimensionError(f"{name} must have shape ({n},), got {np.shape(v)}")
    return a


class LinearModel:
    r"""An affine discrete-time model.

    .. math::

        x_{k+1} = A x_k + B u_k + E d_k + c, \qquad y_k = C x_k + D u_k + D_d d_k + c_y .

    Parameters
    ----------
    A : (nx, nx)
    B : (nx, nu)
    E : (nx, nd), optional (``nd = 0`` when omitted)
    c : (nx,), optional, default 0
    C : (ny, nx), optional; default identity (the output is the state)
    D : (ny, nu), optional, default 0
    Dd : (ny, nd), optional, default 0
    cy : (ny,), optional, default 0
    state_specs, input_specs, disturbance_specs, output_specs : optional signal specs
    """

    def __init__(self, A, B, E=None, c=None, C=None, D=None, *, Dd=None, cy=None,
                 state_specs=None, input_specs=None, disturbance_specs=None, output_specs=None) -> None:
        A = np.atleast_2d(np.asarray(A, dtype=float))
        nx = A.shape[0]
        if A.shape != (nx, nx):
            raise DimensionError(f"A must be square, got shape {A.shape}")
        B = np.asarray(B, dtype=float).reshape(nx, -1) if np.size(B) else np.zeros((nx, 0))
        nu = B.shape[1]
        E = np.zeros((nx, 0)) if E is None else np.asarray(E, dtype=float).reshape(nx, -1)
        nd = E.shape[1]
        c = np.zeros(nx) if c is None else _vec(c, nx, "c")
        C = np.eye(nx) if C is None else np.atleast_2d(np.asarray(C, dtype=float))
        if C.shape[1] != nx:
            raise DimensionError(f"C must have {nx} columns, got shape {C.shape}")
        ny = C.shape[0]
        D = np.zeros((ny, nu)) if D is None else np.asarray(D, dtype=float)
        Dd = np.zeros((ny, nd)) if Dd is None else np.asarray(Dd, dtype=float)
        cy = np.zeros(ny) if cy is None else _vec(cy, ny, "cy")
        if D.shape != (ny, nu):
            raise DimensionError(f"D must have shape ({ny}, {nu}), got {D.shape}")
        if Dd.shape != (ny, nd):
            raise DimensionError(f"Dd must have shape ({ny}, {nd}), got {Dd.shape}")
        for name, M in (("A", A), ("B", B), ("E", E), ("c", c), ("C", C), ("D", D), ("Dd", Dd)):
            if not np.all(np.isfinite(M)):
                raise ConfigurationError(f"{name} must be finite")
        self.A, self.B, self.E, self.c = A, B, E, c
        self.C, self.D, self.Dd, self.cy = C, D, Dd, cy
        self.nx, self.nu, self.nd, self.ny = nx, nu, nd, ny
        self.state_specs = _check_specs(state_specs, nx, "x", "state_specs")
        self.input_specs = _check_specs(input_specs, nu, "u", "input_specs")
        self.disturbance_specs = _check_specs(disturbance_specs, nd, "d", "disturbance_specs")
        self.output_specs = _check_specs(output_specs, ny, "y", "output_specs")

    def _d(self, d):
        return np.zeros(self.nd) if d is None else _vec(d, self.nd, "d")

    def step(self, x, u, d=None) -> np.ndarray:
        """Return the next state ``A x + B u + E d + c``, shape ``(nx,)``."""
        return self.A @ _vec(x, self.nx, "x") + self.B @ _vec(u, self.nu, "u") + self.E @ self._d(d) + self.c

    def output(self, x, u, d=None) -> np.ndarray:
        """Return the output ``C x + D u + Dd d + cy``, shape ``(ny,)``."""
        return self.C @ _vec(x, self.nx, "x") + self.D @ _vec(u, self.nu, "u") + self.Dd @ self._d(d) + self.cy

    def jacobians(self, X, U, D=None):
        """Return the batched ``(F, A, B, E)`` of the protocol; the Jacobians are the constant matrices broadcast to ``N``."""
        X = as_batch(X, self.nx, None, "X")
        N = X.shape[0]
        U = as_batch(U, self.nu, N, "U")
        Dm = np.zeros((N, self.nd)) if D is None else as_batch(D, self.nd, N, "D")
        F = X @ self.A.T + U @ self.B.T + Dm @ self.E.T + self.c
        return (F, np.broadcast_to(self.A, (N, self.nx, self.nx)), np.broadcast_to(self.B, (N, self.nx, self.nu)),
                np.broadcast_to(self.E, (N, self.nx, self.nd)))

    def output_jacobians(self, X, U, D=None):
        """Return the batched ``(Y, Cx, Cu, Cd)`` of the protocol; the Jacobians are ``C``, ``D``, ``Dd`` broadcast to ``N``."""
        X = as_batch(X, self.nx, None, "X")
        N = X.shape[0]
        U = as_batch(U, self.nu, N, "U")
        Dm = np.zeros((N, self.nd)) if D is None else as_batch(D, self.nd, N, "D")
        Y = X @ self.C.T + U @ self.D.T + Dm @ self.Dd.T + self.cy
        return (Y, np.broadcast_to(self.C, (N, self.ny, self.nx)), np.broadcast_to(self.D, (N, self.ny, self.nu)),
                np.broadcast_to(self.Dd, (N, self.ny, self.nd)))

    def to_casadi(self):
        """Return the CasADi functions ``(f, h)`` of the affine model (``SX``; inputs ``x``, ``u``, ``d``)."""
        import casadi as ca

        x, u, d = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("d", self.nd)
        fx = ca.mtimes(ca.DM(self.A), x) + ca.mtimes(ca.DM(self.B), u) + ca.mtimes(ca.DM(self.E), d) + ca.DM(self.c)
        hy = (ca.mtimes(ca.DM(self.C), x) + ca.mtimes(ca.DM(self.D), u) + ca.mtimes(ca.DM(self.Dd), d)
              + ca.DM(self.cy))
        return (ca.Function("f", [x, u, d], [fx], ["x", "u", "d"], ["x_next"]),
                ca.Function("h", [x, u, d], [hy], ["x", "u", "d"], ["y"]))


class BufferedFunction:
    """A CasADi function evaluated through ``Function.buffer()`` into preallocated NumPy arrays.

    ``inputs`` are C-contiguous arrays whose memory the CasADi buffer reads; ``outputs`` are the arrays it
    writes.  Evaluation is ``self()`` after copying new values into ``inputs`` (no allocation).
    :attr:`seconds` is the running total of the time spent in these evaluations (all instances of the process);
    the controllers report its increase over a step as ``ControlStep.timings["model"]``.
    """

    seconds = 0.0

    def __init__(self, fun, in_shapes, out_shapes) -> None:
        self.fun = fun
        self.buf, self.eval = fun.buffer()
        self.inputs = [np.zeros(s) for s in in_shapes]
        self.outputs = [np.zeros(s) for s in out_shapes]
        for i, a in enumerate(self.inputs):
            self.buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
        for i, a in enumerate(self.outputs):
            self.buf.set_res(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12

    def __call__(self) -> list[np.ndarray]:
        """Evaluate the function on the current input arrays; return the output arrays (reused buffers)."""
        t0 = time.perf_counter()
        self.eval()
        BufferedFunction.seconds += time.perf_counter() - t0
        return self.outputs


class CasadiModel:
    r"""A model written as CasADi expressions; numeric evaluation goes through buffered CasADi calls.

    .. math::

        x_{k+1} = f(x_k, u_k, d_k), \qquad y_k = h(x_k, u_k, d_k),

    with ``f`` and ``h`` given as CasADi ``SX``/``MX`` expressions of the symbols ``x``, ``u``, ``d``.
    Batched evaluation along a horizon of length ``N`` uses ``Function.map(N)`` of a function returning
    :math:`f` and its Jacobian with respect to :math:`(x, u, d)` (one AD sweep, split into ``A, B, E``
    afterwards), evaluated through ``Function.buffer()`` into preallocated arrays (about 0.3 µs call
    overhead instead of 20–60 µs with NumPy arguments).  The mapped functions are built once per ``N`` and
    cached.  With ``jit=True`` they are compiled to C by CasADi's JIT (``compiler="shell"``, needs a C
    compiler; about 0.3 s once per ``N``) which makes the evaluation itself 3–5x faster; if compilation
    fails the interpreted function is used.

    Parameters
    ----------
    x, u : casadi symbols (column vectors)
    f : casadi expression, shape (nx, 1)
    d : casadi symbol, optional (``nd = 0`` when omitted)
    h : casadi expression, optional; default ``h = x``
    state_specs, input_specs, disturbance_specs, output_specs : optional signal specs
    jit : bool
        Compile the batched functions (see above).
    """

    def __init__(self, x, u, f, d=None, h=None, *, state_specs=None, input_specs=None,
                 disturbance_specs=None, output_specs=None, name: str = "model", jit: bool = False) -> None:
        import casadi as ca

        if d is None:
            d = ca.SX.sym("d", 0) if isinstance(x, ca.SX) else ca.MX.sym("d", 0)
        if h is None:
            h = x
        nx, nu, nd = x.numel(), u.numel(), d.numel()
        if f.numel() != nx:
            raise DimensionError(f"f must have {nx} entries (the size of x), got {f.numel()}")
        self.nx, self.nu, self.nd, self.ny = nx, nu, nd, int(h.numel())
        self.name = name
        self.jit = bool(jit)
        self.state_specs = _check_specs(state_specs, nx, "x", "state_specs")
        self.input_specs = _check_specs(input_specs, nu, "u", "input_specs")
        self.disturbance_specs = _check_specs(disturbance_specs, nd, "d", "disturbance_specs")
        self.output_specs = _check_specs(output_specs, self.ny, "y", "output_specs")
        f = ca.vec(f)
        h = ca.vec(h)
        self._f = ca.Function("f", [x, u, d], [f], ["x", "u", "d"], ["x_next"])
        self._h = ca.Function("h", [x, u, d], [h], ["x", "u", "d"], ["y"])
        z = ca.vertcat(x, u, d)
        Jf, Jh = ca.jacobian(f, z), ca.jacobian(h, z)
        self._sparsity = {}
        for key, J, rows in (("f", Jf, nx), ("h", Jh, self.ny)):
            S = np.zeros((rows, nx + nu + nd), dtype=bool)
            sp_ = J.sparsity()
            if rows and J.numel():
                r, c = sp_.get_triplet()
                S[np.asarray(r, dtype=int), np.asarray(c, dtype=int)] = True
            self._sparsity[key] = S
        dn = ca.densify
        self._fj = ca.Function("fjac", [x, u, d], [dn(f), dn(Jf)])
        self._hj = ca.Function("hjac", [x, u, d], [dn(h), dn(Jh)])
        self._cache: dict[tuple[str, int], BufferedFunction] = {}

    def to_casadi(self):
        """Return the CasADi functions ``(f, h)`` the model was built from."""
        return self._f, self._h

    def jacobian_sparsity(self) -> dict[str, np.ndarray]:
        """Structural nonzeros of ``A, B, E`` (of ``f``) and ``Cx, Cu, Cd`` (of ``h``) as boolean masks."""
        nx, nu = self.nx, self.nu
        Sf, Sh = self._sparsity["f"], self._sparsity["h"]
        return {"A": Sf[:, :nx], "B": Sf[:, nx:nx + nu], "E": Sf[:, nx + nu:],
                "Cx": Sh[:, :nx], "Cu": Sh[:, nx:nx + nu], "Cd": Sh[:, nx + nu:]}

    def _compile(self, fun, name):
        if not self.jit:
            return fun
        import casadi as ca

        try:
            return ca.Function(name, fun.sx_in() if fun.is_a("SXFunction") else fun.mx_in(),
                               fun.call(fun.sx_in() if fun.is_a("SXFunction") else fun.mx_in()),
                               {"jit": True, "compiler": "shell", "jit_temp_suffix": True,
                                # temporary C/object files go to the system temp folder, not the cwd
                                "jit_options": {"flags": ["-O2"], "verbose": False,
                                                "directory": tempfile.gettempdir() + os.sep}})
        except Exception:  # no compiler or a compilation error: stay interpreted
            return fun

    def _buffered(self, kind: str, N: int) -> BufferedFunction:
        key = (kind, N)
        bf = self._cache.get(key)
        if bf is None:
            nx, nu, nd, ny = self.nx, self.nu, self.nd, self.ny
            ins = [(N, nx), (N, nu), (N, nd)]
            if kind == "f1":
                bf = BufferedFunction(self._f, ins, [(N, nx)])
            elif kind == "h1":
                bf = BufferedFunction(self._h, ins, [(N, ny)])
            else:
                base = self._fj if kind == "fj" else self._hj
                no = nx if kind == "fj" else ny
                fun = base if N == 1 else base.map(N)
                if N > 1:
                    # a CasADi Function name must be a C identifier (a model named "airpath_1.0" would
                    # otherwise make the JIT fail silently and leave the function interpreted)
                    safe = re.sub(r"\W", "_", f"{self.name}_{kind}_{N}")
                    fun = self._compile(ca_expand(fun), safe if safe[:1].isalpha() else f"m_{safe}")
                # CasADi is column-major: the (no x n) Jacobian block of stage k is stored transposed
                # in a C-ordered (N, n, no) array.
                bf = BufferedFunction(fun, ins, [(N, no), (N, nx + nu + nd, no)])
            self._cache[key] = bf
        return bf

    def _eval_single(self, kind, x, u, d):
        bf = self._buffered(kind, 1)
        bf.inputs[0][0] = x
        bf.inputs[1][0] = u
        if self.nd:
            bf.inputs[2][0] = 0.0 if d is None else d
        return bf()[0][0].copy()

    def step(self, x, u, d=None) -> np.ndarray:
        """Return the next state ``f(x, u, d)``, shape ``(nx,)``."""
        return self._eval_single("f1", _vec(x, self.nx, "x"), _vec(u, self.nu, "u"),
                                 None if d is None else _vec(d, self.nd, "d"))

    def output(self, x, u, d=None) -> np.ndarray:
        """Return the output ``h(x, u, d)``, shape ``(ny,)``."""
        return self._eval_single("h1", _vec(x, self.nx, "x"), _vec(u, self.nu, "u"),
                                 None if d is None else _vec(d, self.nd, "d"))

    def _batch(self, kind, X, U, D):
        nx, nu = self.nx, self.nu
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != nx:
            raise DimensionError(f"X must have shape (N, {nx}), got {X.shape}")
        N = X.shape[0]
        bf = self._buffered(kind, N)
        ins = bf.inputs
        ins[0][...] = X
        ins[1][...] = U if np.shape(U) == (N, nu) else as_batch(U, nu, N, "U")
        if self.nd:
            ins[2][...] = 0.0 if D is None else (D if np.shape(D) == (N, self.nd) else as_batch(D, self.nd, N, "D"))
        V, J = bf()
        J = J.transpose(0, 2, 1).copy()          # (N, no, nx+nu+nd)
        return V.copy(), J[:, :, :nx], J[:, :, nx:nx + nu], J[:, :, nx + nu:]

    def jacobians(self, X, U, D=None):
        """Return the batched ``(F, A, B, E)`` of the protocol from the compiled Jacobian function."""
        return self._batch("fj", X, U, D)

    def output_jacobians(self, X, U, D=None):
        """Return the batched ``(Y, Cx, Cu, Cd)`` of the protocol from the compiled Jacobian function."""
        return self._batch("hj", X, U, D)


def ca_expand(fun):
    """``fun`` expanded to an SX function when possible (faster evaluation), else unchanged."""
    try:
        return fun.expand()
    except Exception:  # MX with operations that cannot be expanded
        return fun


class InputLagModel:
    r"""A model whose chosen inputs reach it through first-order lags (the actuators' closed-loop response).

    .. math::

        x^b_{k+1} = f_b(x^b_k,\ \tilde u_k,\ d_k), \qquad \ell_{k+1} = \ell_k + a \odot (u_{k,I} - \ell_k),
        \qquad a_i = 1 - e^{-\Delta t/\tau_i},

    where :math:`\tilde u_k` is :math:`u_k` with the lagged entries :math:`I` replaced by the lag states
    :math:`\ell_k` (the base model sees the value the lag has reached, not the command).  The state is
    :math:`x = [x^b;\ \ell]` (``nx = base.nx + len(lags)``), the inputs and disturbances are the base model's.
    A typical use: a model identified on *measured* signals (an emission RNN fed by the measured intake
    pressure) driven by *set-points* that a faster inner loop tracks with a lag; the lag states start from
    the measurement.

    Parameters
    ----------
    base : DiscreteModel
        The model (its ``dt`` [s], if it has one, is the step of the lags unless ``dt`` is given).
    lags : mapping of input name (or index) to time constant [s]
        The lagged inputs; ``tau = 0`` passes the input through in one step (``a = 1``).
    dt : float, optional
        The sample time [s] (default ``base.dt``).
    """

    def __init__(self, base: Any, lags: Any, dt: float | None = None) -> None:
        names_u = [s.name for s in base.input_specs]
        dt = float(getattr(base, "dt", 0.0) if dt is None else dt)
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"InputLagModel needs a sample time dt > 0 (base.dt or dt=), got {dt!r}")
        idx, taus = [], []
        for key, tau in dict(lags).items():
            i = key if isinstance(key, int | np.integer) else (names_u.index(key) if key in names_u else -1)
            if not (0 <= i < base.nu):
                raise ConfigurationError(f"lagged input {key!r} is not an input of the base model {names_u}")
            if not (isinstance(tau, int | float) and np.isfinite(tau) and tau >= 0):
                raise ConfigurationError(f"time constant of {key!r} must be a number >= 0 [s], got {tau!r}")
            idx.append(int(i))
            taus.append(float(tau))
        if not idx or len(set(idx)) != len(idx):
            raise ConfigurationError(f"lags must name distinct inputs of the base model, got {dict(lags)!r}")
        self.base, self.dt = base, dt
        self.lag_index = np.array(idx)
        self.tau = np.array(taus)
        self.a = np.where(self.tau > 0, 1.0 - np.exp(-dt / np.maximum(self.tau, 1e-300)), 1.0)
        nb, nl = base.nx, len(idx)
        self.nx, self.nu, self.nd, self.ny = nb + nl, base.nu, base.nd, base.ny
        self.state_specs = tuple(base.state_specs) + tuple(base.input_specs[i] for i in idx)
        self.input_specs, self.disturbance_specs = tuple(base.input_specs), tuple(base.disturbance_specs)
        self.output_specs = tuple(base.output_specs)
        for attr in ("controls", "disturbances"):
            if hasattr(base, attr):
                setattr(self, attr, getattr(base, attr))
        # constant Jacobian blocks of the lag states
        self._A_ll = np.diag(1.0 - self.a)
        self._B_l = np.zeros((nl, self.nu))
        self._B_l[np.arange(nl), self.lag_index] = self.a

    def _split(self, X, U):
        nb = self.base.nx
        Ue = np.array(U, dtype=float)
        Ue[..., self.lag_index] = X[..., nb:]
        return X[..., :nb], Ue

    def step(self, x, u, d=None) -> np.ndarray:
        """One step ``[f_b(x_b, u~, d); l + a (u_I - l)]``; vectors or batched ``(N, .)`` arrays."""
        x, u = np.asarray(x, dtype=float), np.asarray(u, dtype=float)
        xb, ue = self._split(x, u)
        lag = x[..., self.base.nx:]
        return np.concatenate([self.base.step(xb, ue, d), lag + self.a * (u[..., self.lag_index] - lag)], axis=-1)

    def output(self, x, u, d=None) -> np.ndarray:
        """Return the base model's output at ``(x_b, u~, d)``."""
        xb, ue = self._split(np.asarray(x, dtype=float), u)
        return self.base.output(xb, ue, d)

    def _chain(self, Jx, Ju):
        """Jacobians of a base-model map w.r.t. the full state and input (lagged columns moved to the state)."""
        Ax = np.concatenate([Jx, Ju[:, :, self.lag_index]], axis=2)
        Bu = np.array(Ju)
        Bu[:, :, self.lag_index] = 0.0
        return Ax, Bu

    def jacobians(self, X, U, D=None):
        """Batched ``(F, A, B, E)`` (the lag rows are constant).

        A base model with ``lagged_jacobians(X, U, D, lag_index, a)`` (:meth:`lmpc.nn.RNN.lagged_jacobians`)
        computes them in one call (the same values); otherwise the base model's :meth:`jacobians` are composed.
        """
        X = as_batch(X, self.nx, None, "X")
        N = X.shape[0]
        U = as_batch(U, self.nu, N, "U")
        fused = getattr(self.base, "lagged_jacobians", None)      # e.g. lmpc.nn.RNN: one compiled call
        if fused is not None:
            out = fused(X, U, D, self.lag_index, self.a)
            if out is not None:
                return out
        xb, ue = self._split(X, U)
        jac = self.base.jacobians(xb, ue, D)
        if len(jac) < 4:
            raise ConfigurationError("InputLagModel needs a base model whose jacobians() return (F, A, B, E)")
        Fb, Ab, Bb, Eb = jac
        nb = self.base.nx
        lag = X[:, nb:]
        F = np.concatenate([Fb, lag + self.a * (U[:, self.lag_index] - lag)], axis=1)
        A = np.zeros((N, self.nx, self.nx))
        B = np.zeros((N, self.nx, self.nu))
        E = np.zeros((N, self.nx, self.nd))
        A[:, :nb], B[:, :nb] = self._chain(Ab, Bb)
        A[:, nb:, nb:] = self._A_ll
        B[:, nb:] = self._B_l
        E[:, :nb] = Eb
        return F, A, B, E

    def output_jacobians(self, X, U, D=None):
        """Batched ``(Y, Cx, Cu, Cd)`` of the base output through the lag substitution."""
        X = as_batch(X, self.nx, None, "X")
        N = X.shape[0]
        U = as_batch(U, self.nu, N, "U")
        xb, ue = self._split(X, U)
        Y, Cx, Cu, Cd = self.base.output_jacobians(xb, ue, D)
        Cxf, Cuf = self._chain(np.asarray(Cx), np.asarray(Cu))
        return Y, Cxf, Cuf, Cd

    def to_casadi(self):
        """Symbolic ``(f, h)`` of the augmented model (the base model's CasADi functions composed)."""
        import casadi as ca

        fb, hb = self.base.to_casadi()
        nb = self.base.nx
        x, u, d = ca.SX.sym("x", self.nx), ca.SX.sym("u", self.nu), ca.SX.sym("d", self.nd)
        parts = [u[i] for i in range(self.nu)]
        for j, i in enumerate(self.lag_index):
            parts[int(i)] = x[nb + j]
        ue = ca.vertcat(*parts)
        xb, lag = x[:nb], x[nb:]
        uI = ca.vertcat(*[u[int(i)] for i in self.lag_index])
        fx = ca.vertcat(fb(xb, ue, d), lag + ca.DM(self.a) * (uI - lag))
        return (ca.Function("f", [x, u, d], [fx], ["x", "u", "d"], ["x_next"]),
                ca.Function("h", [x, u, d], [hb(xb, ue, d)], ["x", "u", "d"], ["y"]))

    def __repr__(self) -> str:
        lags = {self.input_specs[int(i)].name: float(t) for i, t in zip(self.lag_index, self.tau)}
        return f"InputLagModel({self.base!r}, lags={lags}, dt={self.dt})"
