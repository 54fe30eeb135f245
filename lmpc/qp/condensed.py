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

__all__ = ["EQ_ROWS", "CondensedQP", "condense", "CondensedTranscription"]

#: the row blocks of the model equations (eliminated by condensing)
EQ_ROWS = ("x0", "dynamics")


class CondensedQP:
    r"""The condensed QP of a sparse transcribed QP (formulation in the module docstring).

    The one condenser of the package: :class:`CondensedTranscription` and the backend wrapper
    :class:`~lmpc.qp.wrappers.CondensingSolver` both use it.  The index maps of the sparse QP's (fixed)
    pattern are computed once; each :meth:`update` scatters the sparse values into dense arrays, eliminates
    the states with one triangular solve (the model rows are block lower triangular in the states; a general
    solve if a pattern is not) and forms the dense data with NumPy products.  A sparse QP of another pattern
    (other ``nnz`` or index arrays) rebuilds the maps.

    Attributes
    ----------
    qp : QuadraticProgram
        The dense QP in ``w``, stored as CSC with a **full, fixed** pattern (every entry of the upper triangle
        of ``H`` and every entry of ``G``, zeros included), so a backend sees value updates only.
    H, h, G, l, u : ndarray
        The dense data.
    M, m0 : ndarray
        The map :math:`z = M w + m_0` from the condensed to the sparse variables.
    constant : float
        Objective offset: sparse objective = condensed objective + constant.
    ix, iw, eq_rows, rest_rows : ndarray
        Indices of the states and of the remaining variables, of the model rows and of the remaining rows.
    """

    def __init__(self, sparse_qp: QuadraticProgram, layout: QPLayout) -> None:
        if layout is None:
            raise ConfigurationError("condensing needs the QP layout (sparse_qp.layout is None)")
        self.layout = layout
        self.qp: QuadraticProgram | None = None
        self._maps(sparse_qp)
        self.update(sparse_qp)

    def _maps(self, qp: QuadraticProgram) -> None:
        """Index maps of the sparse QP's pattern (computed once per pattern)."""
        layout = self.layout
        n, m = qp.n, qp.m
        xb = layout.variables["x"]
        self.ix = np.arange(xb.start, xb.stop)
        self.iw = np.setdiff1d(np.arange(n), self.ix)
        self.eq_rows = np.concatenate([np.arange(layout.rows[r].start, layout.rows[r].stop) for r in EQ_ROWS])
        self.rest_rows = np.setdiff1d(np.arange(m), self.eq_rows)
        self.n_full, self.m_full, nw = n, m, self.iw.size
        A, P = qp.A, qp.P
        self._pattern = (A.indptr.copy(), A.indices.copy(), P.indptr.copy(), P.indices.copy())
        self._pattern_refs = (A.indptr, A.indices, P.indptr, P.indices)
        acol = np.repeat(np.arange(n), np.diff(A.indptr))
        self._aflat = A.indices * n + acol
        pcol = np.repeat(np.arange(n), np.diff(P.indptr))
        self._pflat = P.indices * n + pcol
        self._pflat_t = pcol * n + P.indices
        self._pdiag = P.indices == pcol
        # the states' block of the model rows: lower triangular (structurally) for the transcriptions' order
        pos_x = np.full(n, -1)
        pos_x[self.ix] = np.arange(self.ix.size)
        pos_eq = np.full(m, -1)
        pos_eq[self.eq_rows] = np.arange(self.eq_rows.size)
        r, c = pos_eq[A.indices], pos_x[acol]
        sel = (r >= 0) & (c >= 0)
        self._lower = bool(np.all(c[sel] <= r[sel]))
        self.M = np.zeros((n, nw))
        self.M[self.iw, np.arange(nw)] = 1.0
        self.m0 = np.zeros(n)
        self._Ad = np.zeros(m * n)
        self._Pd = np.zeros(n * n)
        self.qp = None

    def _same_pattern(self, qp: QuadraticProgram) -> bool:
        a_ptr, a_idx, p_ptr, p_idx = self._pattern
        A, P = qp.A, qp.P
        if qp.n != self.n_full or qp.m != self.m_full or A.nnz != a_idx.size or P.nnz != p_idx.size:
            return False
        refs = (A.indptr, A.indices, P.indptr, P.indices)
        if all(x is y for x, y in zip(refs, self._pattern_refs)):
            return True        # the very index arrays seen before: the transcription writes .data in place
        same = (np.array_equal(A.indptr, a_ptr) and np.array_equal(A.indices, a_idx)
                and np.array_equal(P.indptr, p_ptr) and np.array_equal(P.indices, p_idx))
        if same:
            self._pattern_refs = refs
        return same

    def update(self, sparse_qp: QuadraticProgram) -> QuadraticProgram:
        """Recompute the condensed data from the (updated) sparse QP; returns :attr:`qp` (updated in place)."""
        qp = sparse_qp
        if not self._same_pattern(qp):
            self._maps(qp)
        n = self.n_full
        l_eq, u_eq = qp.l[self.eq_rows], qp.u[self.eq_rows]
        if not np.array_equal(l_eq, u_eq):
            raise ConfigurationError("condensing needs equality model rows (l == u on rows x0 and dynamics)")
        Ad = self._Ad
        Ad[self._aflat] = qp.A.data
        Ad2 = Ad.reshape(self.m_full, n)
        Pd = self._Pd
        Pd[:] = 0.0
        Pd[self._pflat] = qp.P.data
        Pd[self._pflat_t] += np.where(self._pdiag, 0.0, qp.P.data)
        Pf = Pd.reshape(n, n)
        Aeq = Ad2[self.eq_rows]
        rhs = np.column_stack([Aeq[:, self.iw], l_eq])
        if self._lower:
            sol = sla.solve_triangular(Aeq[:, self.ix], rhs, lower=True, check_finite=False)
        else:
            sol = np.linalg.solve(Aeq[:, self.ix], rhs)
        self.M[self.ix] = -sol[:, :-1]
        self.m0[self.ix] = sol[:, -1]
        M, m0 = self.M, self.m0
        H = M.T @ (Pf @ M)
        self.H = 0.5 * (H + H.T)
        Pm0 = Pf @ m0
        self.h = M.T @ (Pm0 + qp.q)
        Ar = Ad2[self.rest_rows]
        self.G = Ar @ M
        Am0 = Ar @ m0
        self.l = qp.l[self.rest_rows] - Am0
        self.u = qp.u[self.rest_rows] - Am0
        self.constant = float(0.5 * m0 @ Pm0 + qp.q @ m0)
        return self._write()

    def _write(self) -> QuadraticProgram:
        """Write the dense data into :attr:`qp` (created on the first call with the full, fixed pattern)."""
        nw, mc = self.H.shape[0], self.G.shape[0]
        if self.qp is None:
            cols, rows = np.tril_indices(nw)          # (col, row) with row <= col, column-major
            self._hidx = (rows, cols)
            indptr = np.concatenate([[0], np.cumsum(np.arange(1, nw + 1))])
            P = sp.csc_matrix((self.H[rows, cols], rows, indptr), shape=(nw, nw))
            A = sp.csc_matrix((self.G.ravel(order="F"), np.tile(np.arange(mc), nw),
                               np.arange(0, mc * (nw + 1), mc)), shape=(mc, nw))
            self.qp = QuadraticProgram(P, self.h.copy(), A, self.l.copy(), self.u.copy())
            return self.qp
        d = self.qp
        d.P.data[:] = self.H[self._hidx]
        d.A.data[:] = self.G.ravel(order="F")
        d.q[:] = self.h
        d.l[:] = self.l
        d.u[:] = self.u
        return d

    def expand(self, w: np.ndarray) -> np.ndarray:
        """Return the full sparse-QP primal vector ``z = M w + m0``."""
        return self.M @ np.asarray(w, dtype=float) + self.m0

    def reduce(self, z: np.ndarray) -> np.ndarray:
        """Return the condensed variables of a full primal vector (e.g. for warm starts)."""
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
        """Update the sparse QP with ``lin`` and ``params``, condense it; return the condensed QP."""
        qp = self.sparse.update(lin, params, **kw)
        if self.condensed is None:
            self.condensed = CondensedQP(qp, self.layout)
            return self.qp
        return self.condensed.update(qp)

    @property
    def qp(self) -> QuadraticProgram:
        """The condensed QP of the last :meth:`update` (an error before the first)."""
        if self.condensed is None or self.condensed.qp is None:
            raise ConfigurationError("call update() before reading the condensed QP")
        return self.condensed.qp

    def solution(self, sol):
        """Return an :class:`~lmpc.ocp.OCPSolution` from a condensed QP solution (or a condensed primal vector)."""
        if self.condensed is None:
            raise ConfigurationError("call update() before reading a solution")
        if isinstance(sol, np.ndarray):
            return self.sparse.solution(self.condensed.expand(sol))
        from dataclasses import replace

        z = None if sol.x is None else self.condensed.expand(sol.x)
        full = replace(sol, x=z, y=None, objective=sol.objective + self.condensed.constant)
        return self.sparse.solution(full)
