"""Names of the variable and row blocks of a transcribed QP.

A :class:`QPLayout` maps every block of the decision vector ``z`` and of the constraint rows ``A z`` to a
name and a shape, so a solution is read back as trajectories::

    layout.var("x", z)        # (N+1, nx) view of the states
    layout.var("u", z)        # (N, nu)
    layout.row("dynamics", y) # (N, nx) multipliers of the model equations
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigurationError, DimensionError

__all__ = ["Block", "QPLayout"]


@dataclass(frozen=True)
class Block:
    """A contiguous block ``[start, stop)`` reshaped to ``shape`` (time-major)."""

    name: str
    start: int
    shape: tuple[int, ...]

    @property
    def size(self) -> int:
        """Number of entries of the block (1 for a scalar block)."""
        return math.prod(self.shape)   # pure-int product (1 for a scalar block); hot in read-back

    @property
    def stop(self) -> int:
        """Index one past the block's last entry."""
        return self.start + self.size

    @property
    def slice(self) -> slice:
        """The block's index range as a ``slice``."""
        return slice(self.start, self.stop)

    def indices(self) -> np.ndarray:
        """Global indices of the block, shaped like the block."""
        return np.arange(self.start, self.stop).reshape(self.shape)


@dataclass
class QPLayout:
    """Ordered variable and row blocks of a QP (see the module docstring)."""

    variables: dict[str, Block] = field(default_factory=dict)
    rows: dict[str, Block] = field(default_factory=dict)
    n: int = 0
    m: int = 0

    def add_variables(self, name: str, shape: tuple[int, ...]) -> Block:
        """Append a variable block ``name`` of ``shape`` after the existing ones; return it (a duplicate name is an error)."""
        if name in self.variables:
            raise ConfigurationError(f"variable block {name!r} already exists")
        b = Block(name, self.n, tuple(int(s) for s in shape))
        self.variables[name] = b
        self.n = b.stop
        return b

    def add_rows(self, name: str, shape: tuple[int, ...]) -> Block:
        """Append a row block ``name`` of ``shape`` after the existing ones; return it (a duplicate name is an error)."""
        if name in self.rows:
            raise ConfigurationError(f"row block {name!r} already exists")
        b = Block(name, self.m, tuple(int(s) for s in shape))
        self.rows[name] = b
        self.m = b.stop
        return b

    def var(self, name: str, z: np.ndarray) -> np.ndarray:
        """Return the block ``name`` of a primal vector ``z`` (length ``n``), reshaped."""
        if name not in self.variables:
            raise ConfigurationError(f"no variable block {name!r}; blocks: {list(self.variables)}")
        z = np.asarray(z)
        if z.shape != (self.n,):
            raise DimensionError(f"z must have shape ({self.n},), got {z.shape}")
        b = self.variables[name]
        return z[b.slice].reshape(b.shape)

    def row(self, name: str, y: np.ndarray) -> np.ndarray:
        """Return the block ``name`` of a row vector (``A z``, ``l``, ``u`` or multipliers ``y``; length ``m``)."""
        if name not in self.rows:
            raise ConfigurationError(f"no row block {name!r}; blocks: {list(self.rows)}")
        y = np.asarray(y)
        if y.shape != (self.m,):
            raise DimensionError(f"row vector must have shape ({self.m},), got {y.shape}")
        b = self.rows[name]
        return y[b.slice].reshape(b.shape)

    def describe(self) -> str:
        """Return a table of the blocks (for notebooks and error messages)."""
        lines = [f"QPLayout: n = {self.n} variables, m = {self.m} rows", "variables:"]
        lines += [f"  {b.name:<24} [{b.start:>5}, {b.stop:>5})  shape {b.shape}" for b in self.variables.values()]
        lines.append("rows:")
        lines += [f"  {b.name:<24} [{b.start:>5}, {b.stop:>5})  shape {b.shape}" for b in self.rows.values()]
        return "\n".join(lines)
