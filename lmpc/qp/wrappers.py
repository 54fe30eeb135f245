r"""Wrappers of a QP backend that keep its interface (``setup``/``update``/``warm_start``/``solve``).

* :class:`BackendProxy` -- the base: forwards everything else to the wrapped backend.
* :class:`CondensingSolver` -- solves each sparse QP in condensed form (:class:`~lmpc.qp.condensed.CondensedQP`).
* :class:`QPRecorder` -- records every k-th QP solved (a copy of the QP and the solution), for test sets.

A controller takes them through its ``wrap_solver`` hook (e.g. ``EconomicMPC.wrap_solver``).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .condensed import CondensedQP

__all__ = ["BackendProxy", "CondensingSolver", "QPRecorder"]


class BackendProxy:
    """Base of the QP-backend wrappers: forwards every attribute it does not define to the wrapped backend."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner

    def __getattr__(self, name: str) -> Any:
        return getattr(self.__dict__["inner"], name)

    @property
    def is_setup(self) -> bool:
        """Whether the wrapped backend is set up."""
        return self.inner.is_setup


class CondensingSolver(BackendProxy):
    r"""Solve a sparse transcribed QP in condensed form (states eliminated) with the wrapped backend.

    Each ``setup``/``update`` condenses the sparse QP with :class:`~lmpc.qp.condensed.CondensedQP` and hands
    its dense QP (a **full, fixed** pattern: the backend sees value updates only) to the backend.  ``solve``
    expands the condensed primal solution back to the sparse variables (:math:`z = M w + m_0`) and adds the
    objective constant; the multipliers are not mapped back (``y = None``).  The condensing time is part of
    the caller's ``update`` phase.

    Parameters
    ----------
    inner : backend
        The wrapped QP backend.
    layout : QPLayout
        The layout of the sparse QPs (the state block and the model rows).
    """

    def __init__(self, inner: Any, layout: Any) -> None:
        super().__init__(inner)
        self.layout = layout
        self.condenser: CondensedQP | None = None

    def _write(self, sparse_qp) -> Any:
        if self.condenser is None:
            self.condenser = CondensedQP(sparse_qp, self.layout)
            return self.condenser.qp
        return self.condenser.update(sparse_qp)

    @property
    def condensed_qp(self) -> Any:
        """The dense QP last handed to the backend (None before the first setup)."""
        return None if self.condenser is None else self.condenser.qp

    def setup(self, qp) -> None:
        """Condense ``qp`` and set the backend up on the dense QP."""
        self.inner.setup(self._write(qp))

    def update(self, qp=None) -> None:
        """Condense the updated sparse ``qp`` and load the dense values into the backend."""
        if qp is None:
            raise ConfigurationError("CondensingSolver.update needs the sparse QP")
        self.inner.update(self._write(qp))

    def warm_start(self, x=None, y=None) -> None:
        """Warm-start the backend from a sparse primal vector ``x`` (reduced to the condensed variables)."""
        if self.condenser is not None and x is not None:
            self.inner.warm_start(self.condenser.reduce(x), None)

    def solve(self):
        """Solve the dense QP; the solution in the sparse variables (objective of the sparse QP)."""
        return self._expand(self.inner.solve())

    def refine(self, tol):
        """Refine the dense QP (:meth:`~lmpc.qp.backends.QPSolver.refine`); the solution in the sparse variables."""
        sol = self.inner.refine(tol)
        return None if sol is None else self._expand(sol)

    def _expand(self, sol):
        if sol.x is None:
            return sol
        c = self.condenser
        return replace(sol, x=c.expand(sol.x), y=None, objective=sol.objective + c.constant)


class QPRecorder(BackendProxy):
    """Records every ``every``-th QP solved through the wrapped backend (a copy of the QP and the solution).

    Used for QP test sets (:func:`lmpc.studies.qpset.export_qp_set`) on a dedicated run, never on a timed one
    (copying costs time).  ``records`` holds dicts with ``index``, ``qp``, ``status``, ``x``, ``objective``,
    ``iterations``.

    Raises
    ------
    ConfigurationError
        If ``every`` is below 1.
    """

    def __init__(self, inner: Any, every: int = 10) -> None:
        super().__init__(inner)
        if int(every) < 1:
            raise ConfigurationError(f"every must be >= 1, got {every!r}")
        self.every = int(every)
        self.count = 0
        self.records: list[dict[str, Any]] = []
        self._qp = None

    def setup(self, qp) -> None:
        """Set the backend up on ``qp`` (remembered for the record)."""
        self._qp = qp
        self.inner.setup(qp)

    def update(self, qp=None) -> None:
        """Load new values into the backend (``qp`` remembered for the record)."""
        if qp is not None:
            self._qp = qp
        self.inner.update(qp)

    def warm_start(self, x=None, y=None) -> None:
        """Forward the warm start."""
        self.inner.warm_start(x, y)

    def solve(self):
        """Solve; every ``every``-th call records a copy of the QP and the solution."""
        sol = self.inner.solve()
        if self.count % self.every == 0 and self._qp is not None:
            self.records.append({"index": self.count, "qp": self._qp.copy(), "status": sol.status.value,
                                 "x": None if sol.x is None else np.array(sol.x, dtype=float),
                                 "objective": float(sol.objective), "iterations": int(sol.iterations)})
        self.count += 1
        return sol
