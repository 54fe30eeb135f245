r"""The feed-forward emission network (paper eq. "FNN layer") at run time: NumPy inference and CasADi.

.. math::

    y_0 = (v - c_v) \oslash r_v,\qquad
    y_i = \mathrm{ReLU}(W_i\,y_{i-1} + b_i),\quad i = 1, \dots, L,\qquad
    \hat y = c_y + r_y \odot y_L

with :math:`v \in \mathbb{R}^{10}` the physical inputs (in the order of
:data:`lmpc.data.schema.FNN_INPUTS`), :math:`\hat y = [\mathrm{NOx}\ \mathrm{ppm}, \mathrm{soot}\ \%]` and
:math:`L = 4` in the paper (three hidden layers and the output layer).  As in the paper the ReLU is applied
to the **output layer too**; with the output offset :math:`c_y = 0` (what the training uses) this makes the
predicted emissions non-negative by construction, which is physically right for NOx and soot, at the cost
of a zero gradient wherever an output pre-activation is negative.  ``output_relu=False`` gives the usual
linear output layer.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import DimensionError
from ..signals import SignalSpec
from .layers import check_layers, vec

__all__ = ["FNN", "FNN_INPUT_SPECS", "FNN_OUTPUT_SPECS"]

FNN_INPUT_SPECS: tuple[SignalSpec, ...] = (
    SignalSpec("p_rail_bar", "bar", 1500.0),
    SignalSpec("soi_deg", "deg CA ATDC", 5.0),
    SignalSpec("u_delta_mg", "mg/stroke", 100.0),
    SignalSpec("torque_nm", "N m", 1000.0),
    SignalSpec("speed_rpm", "rpm", 1500.0),
    SignalSpec("p_im_kpa", "kPa", 200.0),
    SignalSpec("p_em_kpa", "kPa", 250.0),
    SignalSpec("maf_kgh", "kg/h", 1000.0),
    SignalSpec("egr_pos_pct", "%", 50.0),
    SignalSpec("vgt_pos_pct", "%", 50.0),
)
FNN_OUTPUT_SPECS: tuple[SignalSpec, ...] = (SignalSpec("nox_ppm", "ppm", 500.0), SignalSpec("soot_pct", "%", 2.0))


_vec = vec


class FNN:
    r"""Feed-forward ReLU network :math:`\hat y = c_y + r_y \odot f_L(\cdots f_1((v - c_v)\oslash r_v))`.

    Parameters
    ----------
    weights, biases : sequence of ndarray
        ``W_i`` of shape ``(n_i, n_{i-1})`` and ``b_i`` of shape ``(n_i,)``, ``i = 1..L``.
    in_offset, in_scale : array_like, shape (n_0,)
        Input normalisation :math:`y_0 = (v - c_v)/r_v` (the training uses mean and standard deviation).
    out_offset, out_scale : array_like, shape (n_L,)
        Output scaling :math:`\hat y = c_y + r_y y_L` (the training uses :math:`c_y = 0` and
        :math:`r_y` = the standard deviation of the outputs, so that the output ReLU means
        :math:`\hat y \ge 0`).
    inputs, outputs : tuple of SignalSpec
        Names and units of the columns of ``v`` and :math:`\hat y`.
    output_relu : bool
        Apply the ReLU on the output layer (the paper's form; default).
    info : dict, optional
        Free metadata (the artifact manifest sets it on load).
    """

    kind = "fnn"

    def __init__(self, weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], in_offset, in_scale,
                 out_offset, out_scale, inputs: tuple[SignalSpec, ...] = FNN_INPUT_SPECS,
                 outputs: tuple[SignalSpec, ...] = FNN_OUTPUT_SPECS, output_relu: bool = True,
                 info: dict[str, Any] | None = None):
        self.weights, self.biases, self.sizes = check_layers(weights, biases)
        sizes = self.sizes
        n_in, n_out = sizes[0], sizes[-1]
        self.in_offset = _vec(in_offset, n_in, "in_offset")
        self.in_scale = _vec(in_scale, n_in, "in_scale")
        self.out_offset = _vec(out_offset, n_out, "out_offset")
        self.out_scale = _vec(out_scale, n_out, "out_scale")
        if len(inputs) != n_in or len(outputs) != n_out:
            raise DimensionError(f"inputs/outputs: expected {n_in} and {n_out} signal specs, got "
                                 f"{len(inputs)} and {len(outputs)}")
        self.inputs = tuple(inputs)
        self.outputs = tuple(outputs)
        self.output_relu = bool(output_relu)
        self.info: dict[str, Any] = dict(info or {})
        # normalisation folded into the first layer: W1 (v - c)/r + b1 = (W1/r) v + (b1 - W1 (c/r))
        self._W1 = self.weights[0] / self.in_scale
        self._b1 = self.biases[0] - self._W1 @ self.in_offset
        self._WT = [self._W1.T.copy()] + [W.T.copy() for W in self.weights[1:]]
        self._b = [self._b1] + self.biases[1:]

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the network's inputs, in input order."""
        return tuple(s.name for s in self.inputs)

    @property
    def output_names(self) -> tuple[str, ...]:
        """Names of the network's outputs, in output order."""
        return tuple(s.name for s in self.outputs)

    def predict(self, V) -> np.ndarray:
        """Physical outputs for inputs ``V`` of shape ``(N, n_0)`` (or ``(n_0,)``); returns ``(N, n_L)``."""
        V = np.asarray(V, dtype=float)
        single = V.ndim == 1
        Y = V[None, :] if single else V
        if Y.ndim != 2 or Y.shape[1] != self.sizes[0]:
            raise DimensionError(f"V: expected shape (N, {self.sizes[0]}), got {V.shape}")
        last = len(self._WT) - 1
        for i, (WT, b) in enumerate(zip(self._WT, self._b)):
            Y = Y @ WT
            Y += b
            if i < last or self.output_relu:
                np.maximum(Y, 0.0, out=Y)
        Y *= self.out_scale
        Y += self.out_offset
        return Y[0] if single else Y

    __call__ = predict

    def predict_frame(self, df):
        """Predict from a DataFrame holding the input columns; returns a DataFrame of the outputs."""
        import pandas as pd

        Y = self.predict(df[list(self.input_names)].to_numpy(dtype=float))
        return pd.DataFrame(Y, columns=list(self.output_names), index=df.index)

    def casadi_expr(self, v):
        """Return the network applied to a CasADi column vector ``v`` (SX or MX) of physical inputs."""
        import casadi as ca

        y = (v - ca.DM(self.in_offset)) / ca.DM(self.in_scale)
        last = len(self.weights) - 1
        for i, (W, b) in enumerate(zip(self.weights, self.biases)):
            y = ca.mtimes(ca.DM(W), y) + ca.DM(b)
            if i < last or self.output_relu:
                y = ca.fmax(y, 0)
        return ca.DM(self.out_offset) + ca.DM(self.out_scale) * y

    def to_casadi(self):
        """Return a ``casadi.Function`` ``fnn(v) -> y`` of the same network (physical units)."""
        import casadi as ca

        v = ca.SX.sym("v", self.sizes[0])
        return ca.Function("fnn", [v], [self.casadi_expr(v)], ["v"], ["y"])

    def arrays(self) -> dict[str, np.ndarray]:
        """All numeric parameters by name (the content of the artifact's weights file)."""
        out: dict[str, np.ndarray] = {}
        for i, (W, b) in enumerate(zip(self.weights, self.biases), start=1):
            out[f"W{i}"] = W
            out[f"b{i}"] = b
        out.update(in_offset=self.in_offset, in_scale=self.in_scale, out_offset=self.out_offset,
                   out_scale=self.out_scale)
        return out

    def __repr__(self) -> str:
        return f"FNN(sizes={self.sizes}, output_relu={self.output_relu})"
