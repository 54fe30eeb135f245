r"""The quadratic program every backend solves, its solution, and the shared status vocabulary.

A :class:`QuadraticProgram` is in OSQP form

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z \quad \text{s.t.}\quad l \le A z \le u,

with ``P`` symmetric positive semidefinite stored as its **upper triangle** in CSC format, ``A`` in CSC
format, and ``l``/``u`` allowed to hold ``-inf``/``+inf``.  Equality rows have ``l == u``.  The sparsity
patterns of ``P`` and ``A`` are fixed for the life of a controller; only ``P.data``, ``A.data``, ``q``,
``l``, ``u`` change from step to step (explicit zeros are kept in the pattern).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigurationError, DimensionError
from ..status import SolveStatus  # re-exported: the status type lives on the ground floor

INF = np.inf


#: Tolerance presets (absolute and relative primal/dual residual tolerances).
TOLERANCE_PRESETS: dict[str, float] = {"low": 1e-3, "mid": 1e-6, "high": 1e-9}


def tolerance(preset: str | float) -> float:
    """Resolve a tolerance preset name (``low``, ``mid``, ``high``) or a positive float."""
    if isinstance(preset, str):
        try:
            return TOLERANCE_PRESETS[preset]
        except KeyError:
            raise ConfigurationError(
                f"tolerance preset {preset!r} is unknown; expected one of {sorted(TOLERANCE_PRESETS)} or a float"
            ) from None
    value = float(preset)
    if not value > 0:
        raise ConfigurationError(f"tolerance must be > 0, got {preset!r}")
    return value


@dataclass
class QuadraticProgram:
    """A QP in OSQP form; see the module docstring.

    Attributes
    ----------
    P : scipy.sparse.csc_matrix, shape (n, n)
        Upper triangle of the Hessian (CSC, sorted indices, explicit zeros allowed).
    q : ndarray, shape (n,)
    A : scipy.sparse.csc_matrix, shape (m, n)
    l, u : ndarray, shape (m,)
    layout : optional object naming the variable and row blocks (see ``lmpc.qp.layout``).
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    layout: Any = None

    def __post_init__(self) -> None:
        self.P = _as_csc(self.P, "P")
        self.A = _as_csc(self.A, "A")
        self.q = np.asarray(self.q, dtype=float).reshape(-1)
        self.l = np.asarray(self.l, dtype=float).reshape(-1)
        self.u = np.asarray(self.u, dtype=float).reshape(-1)
        self.check()

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.P.shape[0]

    @property
    def m(self) -> int:
        """Number of constraint rows."""
        return self.A.shape[0]

    def check(self) -> None:
        """Check the shapes of ``P``, ``q``, ``A``, ``l``, ``u``; raise :class:`~lmpc.errors.DimensionError` naming the bad one."""
        n, m = self.n, self.m
        if self.P.shape != (n, n):
            raise DimensionError(f"P must be square, got shape {self.P.shape}")
        if self.q.shape != (n,):
            raise DimensionError(f"q must have shape ({n},), got {self.q.shape}")
        if self.A.shape[1] != n:
            raise DimensionError(f"A must have {n} columns, got shape {self.A.shape}")
        if self.l.shape != (m,) or self.u.shape != (m,):
            raise DimensionError(f"l and u must have shape ({m},), got {self.l.shape} and {self.u.shape}")
        if sp.tril(self.P, k=-1).nnz:
            raise ConfigurationError("P must be stored as its upper triangle (found entries below the diagonal)")
        bad = np.flatnonzero(self.l > self.u)
        if bad.size:
            i = int(bad[0])
            raise ConfigurationError(f"infeasible bounds: l[{i}] = {self.l[i]} > u[{i}] = {self.u[i]}")

    def P_full(self) -> sp.csc_matrix:
        """Return the symmetric Hessian (upper + strict upper transposed)."""
        return (self.P + sp.triu(self.P, k=1).T).tocsc()

    def objective(self, z: np.ndarray) -> float:
        """Return the objective ``0.5 z' P z + q' z`` at ``z``."""
        z = np.asarray(z, dtype=float)
        return float(0.5 * z @ (self.P_full() @ z) + self.q @ z)

    def max_violation(self, z: np.ndarray) -> float:
        """Largest bound violation of ``l <= A z <= u`` at ``z`` (0 when feasible)."""
        Az = self.A @ np.asarray(z, dtype=float)
        return float(max(0.0, np.max(self.l - Az, initial=0.0), np.max(Az - self.u, initial=0.0)))

    def copy(self) -> QuadraticProgram:
        """Return a deep copy (the layout is shared)."""
        return QuadraticProgram(self.P.copy(), self.q.copy(), self.A.copy(), self.l.copy(), self.u.copy(),
                                self.layout)

    def to_dense_inequalities(self):
        """Split into ``G z <= h`` and ``A_eq z = b`` (dense-friendly form used by qpsolvers).

        Returns ``(P_full, q, G, h, A_eq, b)`` with sparse matrices; infinite bounds are dropped.
        """
        eq = np.isfinite(self.l) & np.isfinite(self.u) & (self.l == self.u)
        up = np.isfinite(self.u) & ~eq
        lo = np.isfinite(self.l) & ~eq
        A = self.A.tocsr()
        G = sp.vstack([A[up], -A[lo]]).tocsc()
        h = np.concatenate([self.u[up], -self.l[lo]])
        return self.P_full(), self.q, G, h, A[eq].tocsc(), self.l[eq]


@dataclass
class QPSolution:
    """What a backend returns.

    ``x`` and ``y`` are ``None`` unless ``status`` is optimal or inaccurate; an inaccurate solution is
    marked as such and is never presented as optimal.  Times are in seconds.
    """

    status: SolveStatus
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    objective: float = float("nan")
    iterations: int = 0
    setup_time: float = 0.0
    solve_time: float = 0.0
    backend: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the solve succeeded and returned a primal point."""
        return self.status.ok and self.x is not None


def _as_csc(M, name: str) -> sp.csc_matrix:
    if not sp.issparse(M):
        M = sp.csc_matrix(np.asarray(M, dtype=float))
    M = sp.csc_matrix(M, dtype=float)
    if not M.has_sorted_indices:
        M.sort_indices()
    return M
