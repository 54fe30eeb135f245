"""Shared checks of network parameters (dense layers ``y_i = sigma(W_i y_{i-1} + b_i)``)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..errors import DimensionError


def vec(a, n: int, name: str) -> np.ndarray:
    """Return ``a`` as a float vector of length ``n`` (a DimensionError naming ``name`` otherwise)."""
    a = np.asarray(a, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise DimensionError(f"{name}: expected shape ({n},), got {a.shape}")
    return a


def check_layers(weights: Sequence[np.ndarray], biases: Sequence[np.ndarray]):
    """Copy and check the layer parameters; returns ``(weights, biases, sizes)`` with ``sizes = (n_0, .., n_L)``."""
    if len(weights) != len(biases) or not weights:
        raise DimensionError(f"weights/biases: expected the same non-zero number of layers, got "
                             f"{len(weights)} and {len(biases)}")
    Ws = [np.array(W, dtype=float) for W in weights]
    bs = [np.array(b, dtype=float).reshape(-1) for b in biases]
    sizes = [Ws[0].shape[1]]
    for i, (W, b) in enumerate(zip(Ws, bs), start=1):
        if W.ndim != 2 or W.shape[1] != sizes[-1] or b.shape != (W.shape[0],):
            raise DimensionError(f"layer {i}: expected W{i} of shape (n, {sizes[-1]}) and b{i} of shape (n,), "
                                 f"got {W.shape} and {b.shape}")
        sizes.append(W.shape[0])
    return Ws, bs, tuple(sizes)
