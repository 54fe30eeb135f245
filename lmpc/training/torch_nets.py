r"""Torch definitions of the two networks, mirroring :class:`lmpc.nn.FNN` and :class:`lmpc.nn.RNN`.

The torch modules compute in **normalised** coordinates (that is what is trained); the normalisation
constants are stored as buffers and applied by :meth:`TorchFNN.predict` / :meth:`TorchRNN.forward_physical`
so that the physical-unit forward equals the NumPy runtime.  Conversion both ways:
:meth:`TorchFNN.to_runtime` / :meth:`TorchFNN.from_runtime` (and the same for the RNN).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..nn.fnn import FNN, FNN_INPUT_SPECS, FNN_OUTPUT_SPECS
from ..nn.rnn import RNN, RNN_INPUT_SPECS, RNN_STATE_SPECS

__all__ = ["TorchFNN", "TorchRNN"]


def _buf(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a, dtype=float), dtype=torch.float64)


def _linear(layers: nn.ModuleList) -> list[nn.Linear]:
    """Return the ``nn.Linear`` layers of ``layers`` (all of them here), typed as such."""
    return [m for m in layers if isinstance(m, nn.Linear)]


class TorchFNN(nn.Module):
    r"""ReLU MLP :math:`y_i = \mathrm{ReLU}(W_i y_{i-1} + b_i)` on normalised inputs and outputs.

    ``forward(z)`` maps normalised inputs :math:`z = (v - c_v)/r_v` to normalised outputs
    :math:`y_L = (\hat y - c_y)/r_y`; the ReLU is applied to the output layer too when ``output_relu``.
    """

    # buffers (register_buffer): declared so that type checkers see tensors, not ``Tensor | Module``
    in_offset: torch.Tensor
    in_scale: torch.Tensor
    out_offset: torch.Tensor
    out_scale: torch.Tensor

    def __init__(self, sizes: Sequence[int], in_offset, in_scale, out_offset, out_scale, output_relu: bool = True):
        super().__init__()
        self.sizes = tuple(int(s) for s in sizes)
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=torch.float64)
                                    for a, b in zip(self.sizes[:-1], self.sizes[1:]))
        self.output_relu = bool(output_relu)
        self.register_buffer("in_offset", _buf(in_offset))
        self.register_buffer("in_scale", _buf(in_scale))
        self.register_buffer("out_offset", _buf(out_offset))
        self.register_buffer("out_scale", _buf(out_scale))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Map normalised inputs ``z`` (N, n_in) to normalised outputs (N, n_out)."""
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            z = layer(z)
            if i < last or self.output_relu:
                z = torch.relu(z)
        return z

    def normalize_inputs(self, v: torch.Tensor) -> torch.Tensor:
        """Return the physical inputs ``v`` normalised, ``(v - in_offset) / in_scale``."""
        return (v - self.in_offset) / self.in_scale

    def normalize_outputs(self, y: torch.Tensor) -> torch.Tensor:
        """Return the physical outputs ``y`` normalised, ``(y - out_offset) / out_scale``."""
        return (y - self.out_offset) / self.out_scale

    def predict(self, v: torch.Tensor) -> torch.Tensor:
        """Physical inputs -> physical outputs."""
        return self.out_offset + self.out_scale * self.forward(self.normalize_inputs(v))

    def to_runtime(self, inputs=FNN_INPUT_SPECS, outputs=FNN_OUTPUT_SPECS, info=None) -> FNN:
        """Return the NumPy runtime :class:`~lmpc.nn.fnn.FNN` with these weights and scalings (float64 copies)."""
        Ws = [lay.weight.detach().cpu().numpy().astype(float) for lay in _linear(self.layers)]
        bs = [lay.bias.detach().cpu().numpy().astype(float) for lay in _linear(self.layers)]
        return FNN(Ws, bs, self.in_offset.numpy(), self.in_scale.numpy(), self.out_offset.numpy(),
                   self.out_scale.numpy(), inputs, outputs, output_relu=self.output_relu, info=info)

    @classmethod
    def from_runtime(cls, model: FNN) -> TorchFNN:
        """Return a torch copy of the runtime network ``model`` (same weights and scalings)."""
        net = cls(model.sizes, model.in_offset, model.in_scale, model.out_offset, model.out_scale,
                  output_relu=model.output_relu)
        with torch.no_grad():
            for lay, W, b in zip(_linear(net.layers), model.weights, model.biases):
                lay.weight.copy_(_buf(W))
                lay.bias.copy_(_buf(b))
        return net


class TorchRNN(nn.Module):
    r"""tanh MLP :math:`s_i = \tanh(\tilde W_i s_{i-1} + \tilde b_i)`, the one-step map of the RNN.

    ``forward(xi, nu)`` works in normalised coordinates: :math:`\xi = (x - c_x)/r_x`,
    :math:`\nu = (v - c_v)/r_v`, returns :math:`\xi_{k+1} = s_3`.
    """

    # buffers (register_buffer): declared so that type checkers see tensors, not ``Tensor | Module``
    x_offset: torch.Tensor
    x_scale: torch.Tensor
    v_offset: torch.Tensor
    v_scale: torch.Tensor

    def __init__(self, sizes: Sequence[int], x_offset, x_scale, v_offset, v_scale):
        super().__init__()
        self.sizes = tuple(int(s) for s in sizes)
        self.layers = nn.ModuleList(nn.Linear(a, b, dtype=torch.float64)
                                    for a, b in zip(self.sizes[:-1], self.sizes[1:]))
        self.register_buffer("x_offset", _buf(x_offset))
        self.register_buffer("x_scale", _buf(x_scale))
        self.register_buffer("v_offset", _buf(v_offset))
        self.register_buffer("v_scale", _buf(v_scale))

    def forward(self, xi: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        """Map the normalised state ``xi`` and inputs ``nu`` to the normalised next state."""
        s = torch.cat([xi, nu], dim=-1)
        for layer in self.layers:
            s = torch.tanh(layer(s))
        return s

    def forward_physical(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """Physical ``x_k, v_k`` -> physical ``x_{k+1}``."""
        xi = (x - self.x_offset) / self.x_scale
        nu = (v - self.v_offset) / self.v_scale
        return self.x_offset + self.x_scale * self.forward(xi, nu)

    def to_runtime(self, states=RNN_STATE_SPECS, inputs=RNN_INPUT_SPECS, dt: float = 0.1, info=None,
                   controls=None, disturbances=None) -> RNN:
        """Return the NumPy runtime :class:`~lmpc.nn.rnn.RNN` with these weights and scalings (float64 copies)."""
        Ws = [lay.weight.detach().cpu().numpy().astype(float) for lay in _linear(self.layers)]
        bs = [lay.bias.detach().cpu().numpy().astype(float) for lay in _linear(self.layers)]
        return RNN(Ws, bs, self.x_offset.numpy(), self.x_scale.numpy(), self.v_offset.numpy(),
                   self.v_scale.numpy(), states, inputs, dt=dt, controls=controls, disturbances=disturbances,
                   info=info)

    @classmethod
    def from_runtime(cls, model: RNN) -> TorchRNN:
        """Return a torch copy of the runtime network ``model`` (same weights and scalings)."""
        net = cls(model.sizes, model.x_offset, model.x_scale, model.v_offset, model.v_scale)
        with torch.no_grad():
            for lay, W, b in zip(_linear(net.layers), model.weights, model.biases):
                lay.weight.copy_(_buf(W))
                lay.bias.copy_(_buf(b))
        return net
