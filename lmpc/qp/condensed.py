r"""Condensed (dense, states eliminated) form of a transcribed QP, for active-set and dense solvers.

The sparse QP of :class:`~lmpc.qp.transcription.SparseTranscription` splits its variables into states
:math:`x` (the ``x`` block) and the rest :math:`w` (inputs, slacks, epigraph variables), and its rows into
the model equations ``x0`` + ``dynamics``, :math:`A^{eq}_x x + A^{eq}_w w = b` (:math:`A^{eq}_x` block
lower triangular with identity diagonal, hence invertible), and the other rows.  Eliminating

.. math::

    x = T w + t, \qquad T = -(A^{eq}_x)^{-1} A^{eq}_w,\quad t = (A^{eq}_x)^{-1} b,

gives the dense QP in :math:`w` only

.. math::

    \min_w \tfrac12 w^\top H w + h^\top w \quad\text{s.t.}\quad l_c \le G w \le u_c,

with :math:`M = \partial z/\partial w`, :math:`z = M w + m_0`, :math:`H = M^\top P M`,
:math:`h = M^\top (P m_0 + q)`, :math:`G = A_r M`, :math:`l_c = l_r - A_r m_0`, :math:`u_c = u_r - A_r m_0`
(:math:`A_r, l_r, u_r` the remaining rows).  The constant :math:`\tfrac12 m_0^\top P m_0 + q^\top m_0`
is kept in :attr:`CondensedQP.constant`, so objectives match the sparse QP exactly.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp

from ..errors import ConfigurationError
from .layout import QPLayout
from .problem import QuadraticProgram

__all__ = ["CondensedQP", "condense", "CondensedTranscription"]

_EQ_ROWS = ("x0", "dynamics")


class CondensedQP:
    """The condensed QP of a sparse transcribed QP (formulation in the module docstring).

    Attributes
    ----------
    qp : QuadraticProgram
        The dense QP in ``w`` (stored as CSC with the upper triangle of ``H``, for uniform backend use).
    H, h, G, l, u : ndarray
        The dense data.
    constant : float
        Objective offset: sparse objective = condensed objective + constant.
    """

    def __init__(self, sparse_qp: QuadraticProgram, layout: QPLayout) -> None:
        if layout is None:
            raise ConfigurationError("condensing needs the QP layout (sparse_qp.layout is None)")
        n, m = sparse_qp.n, sparse_qp.m
        xb = layout.variables["x"]
        self.ix = np.arange(xb.start, xb.stop)
        self.iw = np.setdiff1d(np.arange(n), self.ix)
        eq = np.concatenate([np.arange(layout.rows[r].start, layout.rows[r].stop) for r in _EQ_ROWS])
        self.eq_rows = eq
        self.rest_rows = np.setdiff1d(np.arange(m), eq)
        self.n_full = n
        self.update(sparse_qp)

    def update(self, sparse_qp: QuadraticProgram) -> QuadraticProgram:
        """Recompute the condensed data from the (updated) sparse QP; returns :attr:`qp`."""
        l_eq, u_eq = sparse_qp.l[self.eq_rows], sparse_qp.u[self.eq_rows]
        if not np.array_equal(l_eq, u_eq):
            raise ConfigurationError("condensing needs equality model rows (l == u on rows x0 and dynamics)")
        A = sparse_qp.A.tocsr()
        Aeq = A[self.eq_rows]
        Ax = Aeq[:, self.ix].toarray()
        Aw = Aeq[:, self.iw].toarray()
        # block lower triangular: a triangular solve is exact and cheap
        T = -sla.solve_triangular(Ax, Aw, lower=True, check_finite=False)
        t = sla.solve_triangular(Ax, l_eq, lower=True, check_finite=False)
        n, nw = self.n_full, self.iw.size
        M = np.zeros((n, nw))
        M[self.ix] = T
        M[self.iw, np.arange(nw)] = 1.0
        m0 = np.zeros(n)
        m0[self.ix] = t
        self.M, self.m0 = M, m0
        Pf = sparse_qp.P_full()
        PM = Pf @ M
        H = M.T @ PM
        H = 0.5 * (H + H.T)
        Pm0 = Pf @ m0
        h = M.T @ (Pm0 + sparse_qp.q)
        Ar = A[self.rest_rows]
        G = np.asarray(Ar @ M)
        Am0 = Ar @ m0
        lc = sparse_qp.l[self.rest_rows] - Am0
        uc = sparse_qp.u[self.rest_rows] - Am0
        self.H, self.h, self.G, self.l, self.u = H, h, G, lc, uc
        self.constant = float(0.5 * m0 @ Pm0 + sparse_qp.q @ m0)
        self.qp = QuadraticProgram(sp.triu(sp.csc_matrix(H)).tocsc(), h, sp.csc_matrix(G), lc, uc)
        return self.qp

    def expand(self, w: np.ndarray) -> np.ndarray:
        """The full sparse-QP primal vector ``z = M w + m0``."""
        return self.M @ np.asarray(w, dtype=float) + self.m0

    def reduce(self, z: np.ndarray) -> np.ndarray:
        """The condensed variables of a full primal vector (e.g. for warm starts)."""
        return np.asarray(z, dtype=float)[self.iw]


def condense(sparse_qp: QuadraticProgram, layout: QPLayout | None = None) -> CondensedQP:
    """Condense a transcribed sparse QP (see :class:`CondensedQP`)."""
    return CondensedQP(sparse_qp, layout if layout is not None else sparse_qp.layout)


class CondensedTranscription:
    """A condensed transcription of an OCP: the sparse transcription, then :class:`CondensedQP`.

    ``update(lin, params)`` returns the dense QP in the inputs, slacks and epigraph variables;
    :meth:`solution` expands a condensed solution back to trajectories.  Options are those of
    :class:`~lmpc.qp.transcription.SparseTranscription`.
    """

    def __init__(self, ocp, **options: Any) -> None:
        from .transcription import SparseTranscription

        self.sparse = SparseTranscription(ocp, **options)
        self.layout = self.sparse.layout
        self.condensed: CondensedQP | None = None

    def update(self, lin, params, **kw) -> QuadraticProgram:
        qp = self.sparse.update(lin, params, **kw)
        if self.condensed is None:
            self.condensed = CondensedQP(qp, self.layout)
        else:
            self.condensed.update(qp)
        return self.condensed.qp

    @property
    def qp(self) -> QuadraticProgram:
        if self.condensed is None:
            raise ConfigurationError("call update() before reading the condensed QP")
        return self.condensed.qp

    def solution(self, sol):
        """An :class:`~lmpc.ocp.OCPSolution` from a condensed QP solution (or a condensed primal vector)."""
        if self.condensed is None:
            raise ConfigurationError("call update() before reading a solution")
        if isinstance(sol, np.ndarray):
            return self.sparse.solution(self.condensed.expand(sol))
        from dataclasses import replace

        z = None if sol.x is None else self.condensed.expand(sol.x)
        full = replace(sol, x=z, y=None, objective=sol.objective + self.condensed.constant)
        return self.sparse.solution(full)
