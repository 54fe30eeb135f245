r"""The control-oriented recurrent emission model (paper eqs. "RNN model" and its layer equation).

.. math::

    x_{k+1} = f_{\mathrm{RNN}}(x_k, v_k),\qquad x = [\mathrm{NOx}\ \mathrm{ppm},\ \mathrm{soot}\ \%],\quad
    v = [p_{im}\ \mathrm{kPa},\ \chi_{egr},\ N_e\ \mathrm{rpm},\ w_{inj}\ \mathrm{mg/stroke}],

with the sample time :math:`T_s = 0.1` s and the network

.. math::

    s_0 = \begin{bmatrix} (x - c_x)\oslash r_x \\ (v - c_v)\oslash r_v \end{bmatrix} \in \mathbb{R}^6,\qquad
    s_i = \tanh(\tilde W_i s_{i-1} + \tilde b_i),\ i = 1, 2, 3,\qquad
    x_{k+1} = c_x + r_x \odot s_3,

hidden layers of 15 and 5 neurons and a tanh output layer of 2.

**Scaling.**  The state uses the same affine map at the input and at the output, so that in normalised
coordinates the recurrence is simply :math:`\xi_{k+1} = s_3(\xi_k, \nu_k)`.  The training sets
:math:`c_x = (x_{\max} + x_{\min})/2` and :math:`r_x = (x_{\max} - x_{\min})/(2m)` from the training data
with a margin :math:`m = 0.8`: the measured range maps to :math:`[-0.8, 0.8]`, well inside the open range
:math:`(-1, 1)` of tanh, so the extremes are reachable without saturating the output neurons, and the model
can predict at most :math:`c_x \pm r_x` (25 % beyond the training range on each side).  The inputs are
min-max scaled to :math:`[-1, 1]` (:math:`c_v` = mid-range, :math:`r_v` = half range).

**Controls and disturbances.**  A :class:`RNN` conforms to the ``DiscreteModel`` protocol
``step(x, u, d)`` / ``jacobians(X, U, D)`` with a chosen partition of the four network inputs into controls
``u`` and measured disturbances ``d``; the default is the EMPC's ``u = [p_im, chi_egr, w_inj]``,
``d = [N_e]``.  :meth:`RNN.with_inputs` returns the same network with another partition.

**Batched Jacobians.**  With :math:`D_i = \mathrm{diag}(1 - s_i^2)` and the normalisation folded into the
first layer (:math:`\hat W_1 = \tilde W_1\,\mathrm{diag}(1/r)`),

.. math::

    \frac{\partial x_{k+1}}{\partial [x; v]} = \mathrm{diag}(r_x)\, D_3 \tilde W_3\, D_2 \tilde W_2\, D_1 \hat W_1,

evaluated for all N stages of a horizon at once (stacked pre-activations, one matmul per layer, reverse
order because the output has only two rows).

**Compiled Jacobians.**  :meth:`RNN.jacobians` evaluates the values and the Jacobians of all N stages in one
call of a CasADi function compiled to C with gcc (:func:`lmpc.engine.kernels.compile_casadi`, cached in
``$LMPC_CACHE_DIR`` or ``~/.cache/lmpc``): the one-stage function ``(z, p) -> (f, J^T)`` of the
architecture, with the weights as the parameter vector ``p`` (one library serves every network of the same
layer sizes and partition sizes), mapped serially over the N stages and called through
``Function.buffer()`` on preallocated arrays.  It is about 3x faster than the NumPy kernel above
(``lmpc bench rnn``: ~12 against ~34 µs for N = 10 on one idle core) and agrees with it to rounding
(~1e-14 relative).  Without a compiler, with ``LMPC_CODEGEN=0`` or ``RNN.codegen = False`` the NumPy
kernel runs (:meth:`RNN.jacobians_numpy`); :attr:`RNN.jacobian_kernel` says which one is used.
The EMPC's airpath-aware prediction (:class:`lmpc.models.InputLagModel` over this network) calls the same
kernel through :meth:`RNN.lagged_jacobians`, which writes the lag states into its input and its outputs
straight into the augmented Jacobians (bit-identical to composing :meth:`RNN.jacobians`).
"""

from __future__ import annotations

import os
import shutil
import threading
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from ..signals import SignalSpec
from .layers import check_layers, vec

__all__ = ["RNN", "RNN_STATE_SPECS", "RNN_INPUT_SPECS", "EMPC_CONTROLS", "EMPC_DISTURBANCES"]

RNN_STATE_SPECS: tuple[SignalSpec, ...] = (SignalSpec("nox_ppm", "ppm", 500.0), SignalSpec("soot_pct", "%", 2.0))
RNN_INPUT_SPECS: tuple[SignalSpec, ...] = (
    SignalSpec("p_im_kpa", "kPa", 200.0),
    SignalSpec("chi_egr", "-", 0.2),
    SignalSpec("speed_rpm", "rpm", 1500.0),
    SignalSpec("w_inj_mg", "mg/stroke", 100.0),
)
EMPC_CONTROLS: tuple[str, ...] = ("p_im_kpa", "chi_egr", "w_inj_mg")
EMPC_DISTURBANCES: tuple[str, ...] = ("speed_rpm",)


_vec = vec

#: compiled one-stage Jacobian functions by architecture ``(sizes, nx, nu, nd)`` (``None``: compilation
#: failed or is off, the NumPy kernel runs)
_COMPILED: dict[tuple, Any] = {}
_COMPILED_LOCK = threading.Lock()


def _stage_function(sizes: tuple[int, ...], nx: int, nz: int):
    """Return the CasADi function ``(z (nz), p) -> (f (nx), J^T (nz, nx))`` of one stage of a tanh network.

    The layer sizes are ``sizes``; ``p`` stacks, per layer, the weights (column-major) and the biases of the folded
    network (input normalisation in the first layer, columns in the order ``[x, u, d]``), then ``r_x``,
    ``c_x``.  The Jacobian is the reverse chain of the module docstring.
    """
    import casadi as ca

    z = ca.SX.sym("z", nz)
    parts, Ws, Hs = [], [], []
    h = z
    for i in range(len(sizes) - 1):
        W = ca.SX.sym(f"W{i}", sizes[i + 1], sizes[i])
        b = ca.SX.sym(f"b{i}", sizes[i + 1])
        parts += [ca.vec(W), b]
        h = ca.tanh(ca.mtimes(W, h) + b)
        Ws.append(W)
        Hs.append(h)
    rx, cx = ca.SX.sym("rx", nx), ca.SX.sym("cx", nx)
    parts += [rx, cx]
    f = cx + rx * h
    M = ca.mtimes(ca.diag(rx * (1 - Hs[-1] ** 2)), Ws[-1])
    for layer in range(len(Ws) - 2, -1, -1):
        M = ca.mtimes(M * ca.repmat((1 - Hs[layer] ** 2).T, nx, 1), Ws[layer])
    return ca.Function("lmpc_rnn_jac", [z, ca.vertcat(*parts)], [ca.densify(f), ca.densify(M.T)], ["z", "p"],
                       ["f", "Jt"])


def _compiled_stage(sizes: tuple[int, ...], nx: int, nu: int, nd: int):
    """Return the compiled one-stage function of :func:`_stage_function`, or ``None``.

    Built once per process and architecture; ``None`` when code generation is off (``LMPC_CODEGEN=0``), no compiler is found or
    compiling fails.
    """
    key = (tuple(sizes), nx, nu, nd)
    with _COMPILED_LOCK:
        if key in _COMPILED:
            return _COMPILED[key]
        fn = None
        if os.environ.get("LMPC_CODEGEN", "1") != "0" and shutil.which(os.environ.get("CC", "gcc")):
            try:
                from ..engine import kernels
            except ImportError:  # pragma: no cover - casadi missing
                pass
            else:
                try:
                    stem = "lmpc_rnn_" + "_".join(str(n) for n in sizes) + f"_{nu}_{nd}"
                    fn = kernels.compile_casadi([_stage_function(tuple(sizes), nx, nx + nu + nd)], stem, "-O2")[0][0]
                except kernels.COMPILE_ERRORS:  # pragma: no cover - compiler problem: the NumPy kernel runs
                    fn = None
        _COMPILED[key] = fn
        return fn


def _as_slice(idx: np.ndarray) -> slice | np.ndarray:
    """Return ``idx`` as a slice when it is a contiguous increasing range (a cheaper index), else itself."""
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


class _HorizonKernel:
    """The compiled stage function mapped over ``N`` stages, bound to preallocated arrays.

    (``Z`` (N, nz) in, ``F`` (N, nx) and ``J`` (N, nx, nz) out; CasADi is column-major, so the
    ``(nz, nx)`` block ``J^T`` of a stage is the C-ordered ``(nx, nz)`` Jacobian).
    """

    def __init__(self, stage, N: int, p: np.ndarray, nx: int, nz: int) -> None:
        self.fn = stage.map(f"lmpc_rnn_jac_map{N}", "serial", N, [1], [])
        self.Z = np.zeros((N, nz))
        self.p = np.ascontiguousarray(p, dtype=float)
        self.F = np.zeros((N, nx))
        self.J = np.zeros((N, nx, nz))
        self.buf, self.call = self.fn.buffer()
        for i, a in enumerate((self.Z, self.p)):
            self.buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
        for i, a in enumerate((self.F, self.J)):
            self.buf.set_res(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12


class RNN:
    r"""One-step tanh network :math:`x_{k+1} = c_x + r_x \odot s_3(x_k, v_k)` (see the module docstring).

    Parameters
    ----------
    weights, biases : sequence of ndarray
        :math:`\tilde W_i` of shape ``(n_i, n_{i-1})`` with ``n_0 = nx + nv`` and :math:`\tilde b_i`;
        the last layer has ``nx`` rows.  Network input order: ``[x; v]`` with ``v`` in the order of
        ``inputs``.
    x_offset, x_scale : array_like, shape (nx,)
        State scaling :math:`c_x, r_x` (same at input and output).
    v_offset, v_scale : array_like, shape (nv,)
        Input scaling :math:`c_v, r_v`.
    states, inputs : tuple of SignalSpec
        Names and units of ``x`` and of the network inputs ``v``.
    dt : float
        Sample time [s].
    controls, disturbances : sequence of str
        Partition of the input names into ``u`` and ``d`` for :meth:`step` / :meth:`jacobians`
        (together a permutation of the input names).  Default: the EMPC's partition if the inputs
        are the paper's, else all inputs are controls.
    info : dict, optional
        Free metadata (the artifact manifest sets it on load).
    """

    kind = "rnn"

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], x_offset, x_scale,
                 v_offset, v_scale, states: tuple[SignalSpec, ...] = RNN_STATE_SPECS,
                 inputs: tuple[SignalSpec, ...] = RNN_INPUT_SPECS, dt: float = 0.1,
                 controls: Sequence[str] | None = None, disturbances: Sequence[str] | None = None,
                 info: dict[str, Any] | None = None):
        self.weights, self.biases, self.sizes = check_layers(weights, biases)
        sizes = self.sizes
        self.states = tuple(states)
        self.inputs = tuple(inputs)
        self.nx = len(self.states)
        self.nv = len(self.inputs)
        if sizes[-1] != self.nx or sizes[0] != self.nx + self.nv:
            raise DimensionError(f"architecture {tuple(sizes)}: expected {self.nx + self.nv} inputs "
                                 f"(nx + nv) and {self.nx} outputs (nx)")
        self.x_offset = _vec(x_offset, self.nx, "x_offset")
        self.x_scale = _vec(x_scale, self.nx, "x_scale")
        self.v_offset = _vec(v_offset, self.nv, "v_offset")
        self.v_scale = _vec(v_scale, self.nv, "v_scale")
        if np.any(self.x_scale <= 0) or np.any(self.v_scale <= 0):
            raise ConfigurationError(f"x_scale/v_scale: expected positive scales, got {self.x_scale} / {self.v_scale}")
        self.dt = float(dt)
        self.info: dict[str, Any] = dict(info or {})
        names = tuple(s.name for s in self.inputs)
        if controls is None and disturbances is None:
            if set(EMPC_CONTROLS) | set(EMPC_DISTURBANCES) == set(names):
                controls, disturbances = EMPC_CONTROLS, EMPC_DISTURBANCES
            else:
                controls, disturbances = names, ()
        elif controls is None:
            controls = tuple(n for n in names if n not in tuple(disturbances or ()))
        elif disturbances is None:
            disturbances = tuple(n for n in names if n not in tuple(controls))
        controls, disturbances = tuple(controls or ()), tuple(disturbances or ())
        if sorted(controls + disturbances) != sorted(names) or len(set(controls + disturbances)) != self.nv:
            raise ConfigurationError(f"controls={list(controls)}, disturbances={list(disturbances)}: expected a "
                                     f"partition of the network inputs {list(names)}")
        self.controls = controls
        self.disturbances = disturbances
        self.nu = len(controls)
        self.nd = len(disturbances)
        self.ny = self.nx
        self._u_idx = np.array([names.index(n) for n in controls], dtype=np.intp)
        self._d_idx = np.array([names.index(n) for n in disturbances], dtype=np.intp)
        self._prepare()

    # ------------------------------------------------------------------ set-up
    def _prepare(self) -> None:
        nx = self.nx
        scale = np.concatenate([self.x_scale, self.v_scale])
        offset = np.concatenate([self.x_offset, self.v_offset])
        W1 = self.weights[0] / scale                       # fold the input normalisation
        b1 = self.biases[0] - W1 @ offset
        order = np.concatenate([np.arange(nx), nx + self._u_idx, nx + self._d_idx])
        self._W1vT = np.ascontiguousarray(W1.T)            # columns in paper order [x, v]
        self._b1 = b1
        self._hidden = [(np.ascontiguousarray(W.T), b) for W, b in zip(self.weights[1:-1], self.biases[1:-1])]
        self._WLT = np.ascontiguousarray(self.weights[-1].T)
        self._bL = self.biases[-1]
        self._nz = nx + self.nv
        # Augmented weights for the batched kernel (biases folded into the matmuls, which saves one
        # broadcast add per layer).  The stacked input gets a constant column of ones, and every hidden
        # layer gets one extra "constant neuron" tanh(40 * 1) == 1.0 exactly in float64 whose outgoing
        # weights are the next layer's bias; its derivative 1 - 1**2 == 0 exactly, so the Jacobian is
        # unchanged.  Layer l maps (n_{l-1} + 1) -> (n_l + 1) columns; the output layer maps to nx.
        Ws = [W1[:, order]] + self.weights[1:]
        bs = [b1] + self.biases[1:]
        aug = []
        for i, (W, b) in enumerate(zip(Ws, bs)):
            last = i == len(Ws) - 1
            A = np.zeros((W.shape[0] + (0 if last else 1), W.shape[1] + 1))
            A[:W.shape[0], :W.shape[1]] = W
            A[:W.shape[0], -1] = b
            if not last:
                A[-1, -1] = 40.0
            aug.append(A)
        self._aug = aug                                     # (n_l [+1], n_{l-1} + 1)
        self._augT = [np.ascontiguousarray(A.T) for A in aug]
        self._augW = [np.ascontiguousarray(A) for A in aug]
        self._zbuf: dict[int, np.ndarray] = {}
        # parameters of the compiled kernel: the folded layers (column-major weights, biases), r_x, c_x
        self._kparams = np.concatenate([a for W, b in zip(Ws, bs) for a in (np.ravel(W, order="F"), b)]
                                       + [self.x_scale, self.x_offset])
        self._kernels: dict[int, _HorizonKernel | None] = {}

    #: ``None``: compiled Jacobians when possible (see the module docstring); ``False``: always the NumPy
    #: kernel; ``True``: compiled, raising ``RuntimeError`` when that is not possible
    codegen: bool | None = None

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_kernels"] = {}                           # CasADi buffers are rebuilt on first use
        state.pop("_lag_layouts", None)
        return state

    def _kernel(self, N: int) -> _HorizonKernel | None:
        if N in self._kernels:
            return self._kernels[N]
        k = None
        if self.codegen is not False:
            stage = _compiled_stage(self.sizes, self.nx, self.nu, self.nd)
            if stage is not None:
                k = _HorizonKernel(stage, N, self._kparams, self.nx, self._nz)
            elif self.codegen:
                raise RuntimeError("RNN.codegen=True but the Jacobian kernel could not be compiled "
                                   "(LMPC_CODEGEN=0, no C compiler, or a compile error)")
        self._kernels[N] = k
        return k

    @property
    def jacobian_kernel(self) -> str:
        """``"compiled"`` or ``"numpy"``: which kernel :meth:`jacobians` uses (for a 10-stage horizon)."""
        return "numpy" if self._kernel(10) is None else "compiled"

    def with_inputs(self, controls: Sequence[str], disturbances: Sequence[str] = ()) -> RNN:
        """Return the same network with another partition of its inputs into controls and disturbances."""
        out = RNN(self.weights, self.biases, self.x_offset, self.x_scale, self.v_offset, self.v_scale,
                  self.states, self.inputs, self.dt, controls=tuple(controls),
                  disturbances=tuple(disturbances), info=self.info)
        if "codegen" in self.__dict__:
            out.codegen = self.codegen
        return out

    # ------------------------------------------------------------------ names
    @property
    def state_names(self) -> tuple[str, ...]:
        """Names of the states, in state order."""
        return tuple(s.name for s in self.states)

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the network inputs ``v`` (paper order)."""
        return tuple(s.name for s in self.inputs)

    @property
    def state_specs(self) -> tuple[SignalSpec, ...]:
        """Specifications (names, units, nominal sizes) of the states."""
        return self.states

    @property
    def input_specs(self) -> tuple[SignalSpec, ...]:
        """Specs of the controls ``u`` (``DiscreteModel`` protocol)."""
        return tuple(self.inputs[i] for i in self._u_idx)

    control_specs = input_specs

    @property
    def output_specs(self) -> tuple[SignalSpec, ...]:
        """Specifications of the outputs: the states (the network's output is its next state)."""
        return self.states

    @property
    def disturbance_specs(self) -> tuple[SignalSpec, ...]:
        """Specifications of the inputs partitioned as disturbances."""
        return tuple(self.inputs[i] for i in self._d_idx)

    # ------------------------------------------------------------------ evaluation
    def _stack(self, X, U, D) -> np.ndarray:
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        N = X.shape[0] if X.ndim == 2 else -1
        if X.ndim != 2 or X.shape[1] != self.nx:
            raise DimensionError(f"X: expected shape (N, {self.nx}), got {X.shape}")
        if U.shape != (N, self.nu):
            raise DimensionError(f"U: expected shape ({N}, {self.nu}), got {U.shape}")
        Z = self._zbuf.get(N)
        if Z is None:
            Z = self._zbuf[N] = np.ones((N, self._nz + 1))     # last column: constant 1 (bias)
        Z[:, :self.nx] = X
        Z[:, self.nx:self.nx + self.nu] = U
        if self.nd:
            if D is None:
                raise DimensionError(f"D: expected shape ({N}, {self.nd}), got None")
            D = np.asarray(D, dtype=float)
            if D.ndim == 1 and D.shape == (self.nd,):
                D = D[None, :]                             # one disturbance vector for all stages
            elif D.shape != (N, self.nd):
                raise DimensionError(f"D: expected shape ({N}, {self.nd}), got {D.shape}")
            Z[:, self.nx + self.nu:self._nz] = D
        return Z

    def _forward_z(self, Z: np.ndarray, W1T: np.ndarray):
        H = np.tanh(Z @ W1T + self._b1)
        hs = [H]
        for WT, b in self._hidden:
            H = np.tanh(H @ WT + b)
            hs.append(H)
        S = np.tanh(H @ self._WLT + self._bL)
        return S, hs

    def forward(self, X, V) -> np.ndarray:
        """``x_{k+1}`` for stacked states ``X (N, nx)`` and full network inputs ``V (N, nv)`` (paper order)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        V = np.atleast_2d(np.asarray(V, dtype=float))
        if X.shape[1] != self.nx or V.shape != (X.shape[0], self.nv):
            raise DimensionError(f"X, V: expected shapes (N, {self.nx}) and (N, {self.nv}), got {X.shape}, {V.shape}")
        S, _ = self._forward_z(np.concatenate([X, V], axis=1), self._W1vT)
        return self.x_offset + self.x_scale * S

    def split_inputs(self, V) -> tuple[np.ndarray, np.ndarray]:
        """Split full inputs ``V (..., nv)`` into ``(U, D)`` by the partition of this model."""
        V = np.asarray(V, dtype=float)
        return V[..., self._u_idx], V[..., self._d_idx]

    def merge_inputs(self, U, D=None) -> np.ndarray:
        """Inverse of :meth:`split_inputs`."""
        U = np.asarray(U, dtype=float)
        V = np.empty(U.shape[:-1] + (self.nv,))
        V[..., self._u_idx] = U
        if self.nd:
            V[..., self._d_idx] = np.asarray(D, dtype=float)
        return V

    def step(self, x, u, d=None) -> np.ndarray:
        """One step ``x_{k+1} = f(x_k, u_k, d_k)``; ``x (nx,)``, ``u (nu,)``, ``d (nd,)`` (or batched ``(N, .)``)."""
        x = np.asarray(x, dtype=float)
        if x.ndim == 1:
            d1 = None if d is None else np.asarray(d, dtype=float).reshape(1, -1)
            return self.step(x.reshape(1, -1), np.asarray(u, dtype=float).reshape(1, -1), d1)[0]
        H = self._stack(x, u, d)
        for AT in self._augT:
            H = H @ AT
            np.tanh(H, out=H)
        return self.x_offset + self.x_scale * H

    __call__ = step

    def jacobians(self, X, U, D=None):
        r"""Return the batched values and Jacobians along a horizon.

        The compiled kernel when available (see the module docstring), else :meth:`jacobians_numpy`.

        Parameters
        ----------
        X : ndarray, shape (N, nx)
        U : ndarray, shape (N, nu)
        D : ndarray, shape (N, nd) or (nd,), optional when ``nd == 0``

        Returns
        -------
        F : ndarray, shape (N, nx)
            :math:`f(x_k, u_k, d_k)` (a fresh array).
        A, B, E : ndarray, shapes (N, nx, nx), (N, nx, nu), (N, nx, nd)
            :math:`\partial f/\partial x`, :math:`\partial f/\partial u`, :math:`\partial f/\partial d`
            (views of one freshly allocated ``(N, nx, nx + nu + nd)`` array).
        """
        X = np.asarray(X, dtype=float)
        N, k = self._kernel_for(X)
        if k is None:
            return self.jacobians_numpy(X, U, D)
        nx, nu = self.nx, self.nu
        U = self._checked_u(X, U, N, nx)
        Z = k.Z
        Z[:, :nx] = X
        Z[:, nx:nx + nu] = U
        self._write_d(Z, D, N, nx + nu)
        k.call()
        J = k.J.copy()
        return k.F.copy(), J[:, :, :nx], J[:, :, nx:nx + nu], J[:, :, nx + nu:]

    def _checked_u(self, X, U, N, nx):
        """Return ``U`` as a float array after checking the shapes of ``X`` (N, nx) and ``U`` (N, nu)."""
        U = np.asarray(U, dtype=float)
        if X.shape[1] != nx:
            raise DimensionError(f"X: expected shape (N, {nx}), got {X.shape}")
        if U.shape != (N, self.nu):
            raise DimensionError(f"U: expected shape ({N}, {self.nu}), got {U.shape}")
        return U

    def _write_d(self, Z, D, N, col):
        """Write the disturbances ``D`` ((N, nd) or (nd,)) into the kernel input ``Z`` from column ``col``."""
        nd = self.nd
        if not nd:
            return
        if D is None:
            raise DimensionError(f"D: expected shape ({N}, {nd}), got None")
        D = np.asarray(D, dtype=float)
        if not (D.shape == (N, nd) or D.shape == (nd,)):
            raise DimensionError(f"D: expected shape ({N}, {nd}), got {D.shape}")
        Z[:, col:] = D

    def _kernel_for(self, X):
        """Return ``(N, kernel)`` for a horizon of ``X``'s rows (kernel ``None``: no compiled kernel)."""
        N = X.shape[0] if X.ndim == 2 else -1
        k = self._kernels.get(N) if N > 0 else None
        if k is None and N > 0 and N not in self._kernels:
            k = self._kernel(N)
        return N, k

    def lagged_jacobians(self, X, U, D, lag_index, a):
        r"""Return ``(F, A, B, E)`` of this network behind first-order input lags, or ``None``.

        The model of :class:`lmpc.models.InputLagModel` (``base`` = this network): the state is
        ``[x; l]`` with one lag state per lagged input ``lag_index`` (the network reads ``l`` in place of
        those inputs) and ``l_{k+1} = l_k + a (u_I - l_k)``.  One call of the compiled kernel, its outputs
        written straight into the augmented arrays (the same values as the wrapper's composition of
        :meth:`jacobians`: copies and the same lag arithmetic).  ``None`` when the compiled kernel is not
        available (the caller composes :meth:`jacobians` then).

        Parameters
        ----------
        X : ndarray, shape (N, nx + nl)
        U : ndarray, shape (N, nu)
        D : ndarray, shape (N, nd) or (nd,), optional when ``nd == 0``
        lag_index : ndarray of int, shape (nl,)
            The lagged inputs (distinct indices into ``u``).
        a : ndarray, shape (nl,)
            The lag gains.

        Returns
        -------
        (F, A, B, E) or None
            ``F`` (N, nx + nl) a fresh array; ``A``, ``B``, ``E`` views of one fresh
            ``(N, nx + nl, nx + nl + nu + nd)`` array.
        """
        X = np.asarray(X, dtype=float)
        N, k = self._kernel_for(X)
        if k is None:
            return None
        nb, nu = self.nx, self.nu
        li, zl, free, zf, cols, T = self._lag_layout(lag_index, a, N)
        nx = T.shape[1]
        U = self._checked_u(X, U, N, nx)
        Z = k.Z
        lag = X[:, nb:]
        Z[:, :nb] = X[:, :nb]
        Z[:, zl] = lag                          # the network reads the lag states in place of the lagged inputs
        Z[:, zf] = U[:, free]
        self._write_d(Z, D, N, nb + nu)
        k.call()
        F = np.empty((N, nx))
        F[:, :nb] = k.F
        Fl = F[:, nb:]                          # l + a (u_I - l), the lag model's arithmetic
        np.subtract(U[:, li], lag, out=Fl)
        np.multiply(a, Fl, out=Fl)
        np.add(lag, Fl, out=Fl)
        J = T.copy()                            # the constant lag rows, zeros in the network rows
        J[:, :nb, cols] = k.J                   # each network column to its column of [A | B | E]
        return F, J[:, :, :nx], J[:, :, nx:nx + nu], J[:, :, nx + nu:]

    def _lag_layout(self, lag_index, a, N: int):
        """Return the index data and the template of :meth:`lagged_jacobians` (cached per lags and ``N``).

        ``(li, zl, free, zf, cols, T)``: the lagged inputs and their network columns, the other inputs and
        theirs (slices when contiguous: cheaper than index arrays), the network-column to ``[A | B | E]``-column
        map and the ``(N, nx + nl, nx + nl + nu + nd)`` template with the constant lag rows.
        """
        cache = self.__dict__.setdefault("_lag_layouts", {})
        hit = cache.get((id(lag_index), id(a), N))
        if hit is not None and hit[0] is lag_index and hit[1] is a:
            return hit[2]
        li = np.asarray(lag_index, dtype=np.intp).reshape(-1)
        av = np.asarray(a, dtype=float).reshape(-1)
        nb, nu, nd = self.nx, self.nu, self.nd
        nl = li.size
        if av.shape != (nl,) or nl == 0 or len(set(li.tolist())) != nl or li.min() < 0 or li.max() >= nu:
            raise DimensionError(f"lag_index must be distinct inputs in [0, {nu}) with one gain a per lag, got "
                                 f"{li.tolist()} and {av.tolist()}")
        nx = nb + nl
        free = np.setdiff1d(np.arange(nu), li)
        cols = np.empty(nb + nu + nd, dtype=np.intp)      # network input column -> column of [A | B | E]
        cols[:nb] = np.arange(nb)
        cols[nb + li] = nb + np.arange(nl)
        cols[nb + free] = nx + free
        cols[nb + nu:] = nx + nu + np.arange(nd)
        T = np.zeros((N, nx, nx + nu + nd))
        T[:, nb:, nb:nx] = np.diag(1.0 - av)
        T[:, np.arange(nb, nx), nx + li] = av
        T.setflags(write=False)
        out = (_as_slice(li), _as_slice(nb + li), _as_slice(free), _as_slice(nb + free), cols, T)
        cache[(id(lag_index), id(a), N)] = (lag_index, a, out)      # the objects kept: their ids stay valid
        return out

    def jacobians_numpy(self, X, U, D=None):
        r"""Batched values and Jacobians along a horizon with the NumPy kernel (module docstring).

        Parameters
        ----------
        X : ndarray, shape (N, nx)
        U : ndarray, shape (N, nu)
        D : ndarray, shape (N, nd), optional when ``nd == 0``

        Returns
        -------
        F : ndarray, shape (N, nx)
            :math:`f(x_k, u_k, d_k)`.
        A, B, E : ndarray, shapes (N, nx, nx), (N, nx, nu), (N, nx, nd)
            :math:`\partial f/\partial x`, :math:`\partial f/\partial u`, :math:`\partial f/\partial d`
            (views of one freshly allocated ``(N, nx, nx + nu + nd)`` array).
        """
        H = self._stack(X, U, D)
        N = H.shape[0]
        hs = []
        for AT in self._augT:                              # forward, all N stages at once
            H = H @ AT
            np.tanh(H, out=H)
            hs.append(H)
        S = hs.pop()
        F = S * self.x_scale
        G = F * S                                          # G = r_x (1 - s^2) = r_x - (r_x s) s
        np.subtract(self.x_scale, G, out=G)
        F += self.x_offset
        # reverse-mode chain diag(G) W_L D_{L-1} W_{L-1} ... D_1 W_1, as 2-D matmuls on (N*nx, .) blocks
        augW = self._augW
        Hl = hs.pop()
        Dl = Hl * Hl
        np.subtract(1.0, Dl, out=Dl)
        M = G[:, :, None] * Dl[:, None, :]
        M *= augW[-1]
        for l in range(len(augW) - 2, -1, -1):
            M = M.reshape(N * self.nx, -1) @ augW[l]
            if l:
                Hl = hs.pop()
                Dl = Hl * Hl
                np.subtract(1.0, Dl, out=Dl)
                M = M.reshape(N, self.nx, -1)
                M *= Dl[:, None, :]
        J = M.reshape(N, self.nx, -1)
        nx, nu = self.nx, self.nu
        return F, J[:, :, :nx], J[:, :, nx:nx + nu], J[:, :, nx + nu:self._nz]

    def rollout(self, x0, U, D=None) -> np.ndarray:
        """Simulate ``N`` steps from ``x0``; returns the trajectory ``(N + 1, nx)`` (row 0 is ``x0``)."""
        U = np.asarray(U, dtype=float)
        N = U.shape[0]
        V = self.merge_inputs(U, None if D is None else np.asarray(D, dtype=float).reshape(N, -1))
        X = np.empty((N + 1, self.nx))
        X[0] = _vec(x0, self.nx, "x0")
        for k in range(N):
            X[k + 1] = self.forward(X[k:k + 1], V[k:k + 1])[0]
        return X

    # ------------------------------------------------------------------ symbolic
    def casadi_expr(self, x, v):
        """Return the network on CasADi column vectors ``x (nx)`` and full inputs ``v (nv)`` (SX or MX)."""
        import casadi as ca

        s = ca.vertcat((x - ca.DM(self.x_offset)) / ca.DM(self.x_scale),
                       (v - ca.DM(self.v_offset)) / ca.DM(self.v_scale))
        for W, b in zip(self.weights, self.biases):
            s = ca.tanh(ca.mtimes(ca.DM(W), s) + ca.DM(b))
        return ca.DM(self.x_offset) + ca.DM(self.x_scale) * s

    def casadi_step(self):
        """``casadi.Function`` ``rnn(x, u, d) -> x_next`` with this model's partition of the inputs."""
        import casadi as ca

        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        d = ca.SX.sym("d", self.nd)
        parts = [None] * self.nv
        for j, i in enumerate(self._u_idx):
            parts[i] = u[j]
        for j, i in enumerate(self._d_idx):
            parts[i] = d[j]
        v = ca.vertcat(*parts)
        return ca.Function("rnn", [x, u, d], [self.casadi_expr(x, v)], ["x", "u", "d"], ["x_next"])

    def to_casadi(self):
        """Return ``(f, h)`` as ``casadi.Function`` objects of ``(x, u, d)`` (``DiscreteModel`` protocol).

        ``f`` is :meth:`casadi_step`, ``h(x, u, d) = x`` (the states are the measured emissions).
        """
        import casadi as ca

        f = self.casadi_step()
        x = ca.SX.sym("x", self.nx)
        u = ca.SX.sym("u", self.nu)
        d = ca.SX.sym("d", self.nd)
        h = ca.Function("h", [x, u, d], [x], ["x", "u", "d"], ["y"])
        return f, h

    # ------------------------------------------------------------------ outputs (y = x)
    def output(self, x, u=None, d=None) -> np.ndarray:
        """``h(x, u, d) = x``."""
        return np.array(x, dtype=float)

    def output_jacobians(self, X, U, D=None):
        """Batched ``(Y, Cx, Cu, Cd)`` of ``h = x``."""
        X = np.asarray(X, dtype=float)
        N = X.shape[0]
        return (X.copy(), np.broadcast_to(np.eye(self.nx), (N, self.nx, self.nx)),
                np.zeros((N, self.nx, self.nu)), np.zeros((N, self.nx, self.nd)))

    def arrays(self) -> dict[str, np.ndarray]:
        """All numeric parameters by name (the content of the artifact's weights file)."""
        out: dict[str, np.ndarray] = {}
        for i, (W, b) in enumerate(zip(self.weights, self.biases), start=1):
            out[f"W{i}"] = W
            out[f"b{i}"] = b
        out.update(x_offset=self.x_offset, x_scale=self.x_scale, v_offset=self.v_offset, v_scale=self.v_scale)
        return out

    def __repr__(self) -> str:
        return (f"RNN(sizes={self.sizes}, dt={self.dt}, controls={list(self.controls)}, "
                f"disturbances={list(self.disturbances)})")
