r"""Successive linearization of a model along a trajectory into LTV data.

Along an expansion trajectory :math:`(\bar x_k, \bar u_k, d_k)`, ``k = 0..N-1``,

.. math::

    f(x, u, d_k) \approx F_k + A_k (x - \bar x_k) + B_k (u - \bar u_k),
    \qquad F_k = f(\bar x_k, \bar u_k, d_k),

which gives two prediction forms:

* **positional**: :math:`x_{k+1} = A_k x_k + B_k u_k + c_k` with :math:`c_k = F_k - A_k\bar x_k - B_k\bar u_k`;
* **velocity** (rate-based): :math:`x_{k+1} - x_k = A_k (x_k - x_{k-1}) + B_k (u_k - u_{k-1}) +
  E_k (d_k - d_{k-1})`, started from the measured current and previous states :math:`x_0, x_{-1}`, the
  previous input :math:`u_{-1}` and disturbance :math:`d_{-1}`.  The affine terms :math:`c_k` cancel, so
  a constant model error does not bias the prediction (offset-free behaviour).

Outputs are linearized at ``k = 0..N`` (input and disturbance of step ``N-1`` held at ``k = N``):
:math:`h(x, u, d_k) \approx Y_k + C^x_k (x - \bar x_k) + C^u_k (u - \bar u_k)`.

The default expansion trajectory is the previous solution shifted by one step with the last stage
repeated (:func:`shift`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import ConfigurationError, DimensionError
from .models import DiscreteModel, as_batch

__all__ = ["LTVTrajectory", "as_index", "fd_jacobians", "grid_key", "hold_stages", "linearize", "shift", "shift_grid"]


@dataclass
class LTVTrajectory:
    r"""Stacked linearization data along an expansion trajectory (see the module docstring).

    Attributes
    ----------
    X : (N+1, nx) expansion states (``X[N]`` is used for the terminal output only)
    U : (N, nu) expansion inputs
    D : (N, nd) disturbances
    F : (N, nx) ``f(X[k], U[k], D[k])``
    A, B, E : (N, nx, nx), (N, nx, nu), (N, nx, nd) Jacobians of ``f``
    c : (N, nx) affine term of the positional form
    Y : (N+1, ny) outputs ``h(X[k], U[min(k,N-1)], D[min(k,N-1)])`` (empty when outputs are not needed)
    Cx, Cu, Cd : (N+1, ny, nx), (N+1, ny, nu), (N+1, ny, nd) output Jacobians
    """

    X: np.ndarray
    U: np.ndarray
    D: np.ndarray
    F: np.ndarray
    A: np.ndarray
    B: np.ndarray
    E: np.ndarray
    c: np.ndarray
    Y: np.ndarray
    Cx: np.ndarray
    Cu: np.ndarray
    Cd: np.ndarray

    @property
    def N(self) -> int:
        """Number of stages (rows of ``U``)."""
        return self.U.shape[0]

    def predict(self, x0, U, *, form: str = "positional", x_prev=None, u_prev=None, D=None,
                d_prev=None) -> np.ndarray:
        """Roll the linear prediction from ``x0`` under inputs ``U`` (N, nu); returns ``(N+1, nx)``.

        The velocity form needs ``x_prev`` and ``u_prev`` (and ``d_prev`` when ``nd > 0``; ``D`` defaults
        to the linearization disturbances).
        """
        N, nx = self.N, self.X.shape[1]
        U = as_batch(U, self.U.shape[1], N, "U")
        X = np.empty((N + 1, nx))
        X[0] = x0
        if form == "positional":
            for k in range(N):
                X[k + 1] = self.A[k] @ X[k] + self.B[k] @ U[k] + self.c[k]
            return X
        if form != "velocity":
            raise ConfigurationError(f"form must be 'positional' or 'velocity', got {form!r}")
        if x_prev is None or u_prev is None:
            raise ConfigurationError("the velocity form needs x_prev and u_prev")
        D = self.D if D is None else as_batch(D, self.D.shape[1], N, "D")
        nd = D.shape[1]
        xm, um = np.asarray(x_prev, dtype=float), np.asarray(u_prev, dtype=float)
        dm = (np.asarray(d_prev, dtype=float) if d_prev is not None else D[0]) if nd else np.zeros(0)
        for k in range(N):
            X[k + 1] = (X[k] + self.A[k] @ (X[k] - xm) + self.B[k] @ (U[k] - um)
                        + (self.E[k] @ (D[k] - dm) if nd else 0.0))
            xm, um, dm = X[k], U[k], D[k]
        return X


def shift(X: np.ndarray, U: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Return the previous plan shifted by one step, last stage repeated; ``X[0]`` replaced by ``x0`` when given."""
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    Xs = np.concatenate([X[1:], X[-1:]], axis=0)
    Us = np.concatenate([U[1:], U[-1:]], axis=0)
    if x0 is not None:
        Xs[0] = x0
    return Xs, Us


def affine_term(F: np.ndarray, A: np.ndarray, B: np.ndarray, X: np.ndarray, U: np.ndarray) -> np.ndarray:
    """``c_k = F_k - A_k x_k - B_k u_k`` (N, nx) of the expansion along ``X[:N]``, ``U``."""
    N = U.shape[0]
    c = F - np.matmul(A, X[:N, :, None])[:, :, 0]
    c -= np.matmul(B, U[:, :, None])[:, :, 0]
    return c


def as_index(rows: np.ndarray):
    """Return a slice when ``rows`` is a contiguous increasing range (indexing then gives a view), else ``rows``."""
    rows = np.asarray(rows, dtype=np.intp)
    if rows.size and np.array_equal(rows, np.arange(rows[0], rows[0] + rows.size)):
        return slice(int(rows[0]), int(rows[0]) + rows.size)
    return rows


def grid_key(stage_steps: Any) -> tuple[int, ...]:
    """Return a grid's stage lengths as the tuple that keys this module's caches (a tuple is taken as it is).

    Controllers convert their grid once and pass the tuple to :func:`hold_stages` and :func:`shift_grid`.
    """
    if isinstance(stage_steps, tuple):
        return stage_steps
    return tuple(int(k) for k in np.asarray(stage_steps).reshape(-1))


@functools.lru_cache(maxsize=32)
def _running_stages(m: tuple[int, ...]) -> tuple:
    """Return the stages still running at inner steps ``r = 1 .. max(m) - 1`` of a grid (an index or a slice each)."""
    mm = np.asarray(m)
    return tuple(as_index(np.flatnonzero(mm > r)) for r in range(1, int(mm.max())))


def hold_stages(A1: np.ndarray, B1: np.ndarray, E1: np.ndarray, stage_steps: np.ndarray | tuple[int, ...]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r"""Return the stage Jacobians of step Jacobians held through stages of ``stage_steps`` model steps.

    :math:`A_k = A_{1,k}^{m_k}`, :math:`B_k = \sum_{j<m_k} A_{1,k}^j B_{1,k}` (the same for :math:`E`): the
    sensitivities of stage ``k`` when the one-step Jacobians at its start hold through it.  ``A1`` (N, nx, nx),
    ``B1`` (N, nx, nu), ``E1`` (N, nx, nd); the inputs are not modified.  Stages that are still running at inner
    step ``r`` form a contiguous range when ``stage_steps`` is monotone (the usual grids), and are then updated
    through views.
    """
    A1, B1, E1 = (np.ascontiguousarray(a, dtype=float) for a in (A1, B1, E1))
    P, SB, SE = A1.copy(), B1.copy(), E1.copy()
    for a in _running_stages(grid_key(stage_steps)):
        Pa = P[a]
        SB[a] += np.matmul(Pa, B1[a])
        SE[a] += np.matmul(Pa, E1[a])
        P[a] = np.matmul(A1[a], Pa)
    return P, SB, SE


def linearize(model: DiscreteModel, X: np.ndarray, U: np.ndarray, D: np.ndarray | None = None, *,
              outputs: bool = True, fd_step: float = 1e-6, stage_steps: np.ndarray | None = None) -> LTVTrajectory:
    """Linearize ``model`` along ``X`` ((N+1, nx) or (N, nx)), ``U`` (N, nu), ``D`` (N, nd).

    When ``X`` has ``N`` rows the terminal expansion state is ``f(X[N-1], U[N-1], D[N-1])``.  With
    ``outputs=False`` the output data are left empty (``ny`` = 0 arrays).  A model whose ``jacobians``
    returns only ``(F, A, B)`` gets ``E`` by central finite differences of step ``fd_step``.

    ``stage_steps`` (N ints >= 1, see :class:`lmpc.ocp.OCP`): stage ``k`` is the model applied ``m_k``
    times from ``X[k]`` with ``U[k]``, ``D[k]`` held; ``F``, ``A``, ``B``, ``E`` are then those of that
    composite map (exact: the step Jacobians chained along the intermediate states).
    """
    if stage_steps is not None and np.any(np.asarray(stage_steps) != 1):
        return _linearize_stages(model, X, U, D, np.asarray(stage_steps, dtype=int), outputs, fd_step)
    nx, nu, nd, ny = model.nx, model.nu, model.nd, model.ny
    U = as_batch(U, nu, None, "U")
    N = U.shape[0]
    X = np.asarray(X, dtype=float)
    if X.shape not in ((N + 1, nx), (N, nx)):
        raise DimensionError(f"X must have shape ({N + 1}, {nx}) or ({N}, {nx}), got {X.shape}")
    D = np.zeros((N, 0)) if nd == 0 else as_batch(D if D is not None else np.zeros(nd), nd, N, "D")
    jac = model.jacobians(X[:N], U, D if nd else None)
    F, A, B = np.asarray(jac[0], dtype=float), np.asarray(jac[1], dtype=float), np.asarray(jac[2], dtype=float)
    if len(jac) >= 4:
        E = np.asarray(jac[3], dtype=float)
    elif nd:
        E = _fd_E(model, X[:N], U, D, fd_step)
    else:
        E = np.zeros((N, nx, 0))
    if X.shape[0] == N:
        X = np.vstack([X, F[-1:]])
    c = affine_term(F, A, B, X, U)
    if outputs and ny:
        idx = np.minimum(np.arange(N + 1), N - 1)
        Y, Cx, Cu, Cd = (np.asarray(a, dtype=float) for a in model.output_jacobians(X, U[idx], D[idx] if nd else None))
    else:
        Y, Cx, Cu, Cd = _no_outputs(N, nx, nu, nd)
    return LTVTrajectory(X=X, U=np.asarray(U), D=D, F=F, A=A, B=B, E=E, c=c, Y=Y, Cx=Cx, Cu=Cu, Cd=Cd)


_EMPTY: dict[tuple[int, int, int, int], tuple[np.ndarray, ...]] = {}


def _no_outputs(N: int, nx: int, nu: int, nd: int) -> tuple[np.ndarray, ...]:
    """Return the empty output data ``(Y, Cx, Cu, Cd)`` (size-0 arrays, shared between calls: nothing to write)."""
    key = (N, nx, nu, nd)
    out = _EMPTY.get(key)
    if out is None:
        out = _EMPTY[key] = (np.zeros((N + 1, 0)), np.zeros((N + 1, 0, nx)), np.zeros((N + 1, 0, nu)),
                             np.zeros((N + 1, 0, nd)))
    return out


def _fd_E(model, X, U, D, h):
    N, nd = D.shape
    E = np.empty((N, model.nx, nd))
    for k in range(N):
        for j in range(nd):
            dp, dm = D[k].copy(), D[k].copy()
            dp[j] += h
            dm[j] -= h
            E[k, :, j] = (model.step(X[k], U[k], dp) - model.step(X[k], U[k], dm)) / (2 * h)
    return E


def fd_jacobians(fun, X: np.ndarray, U: np.ndarray, D: np.ndarray | None = None, h: float = 1e-6):
    """Central finite-difference Jacobians of ``fun(x, u, d)`` at every row: ``(Jx, Ju, Jd)``, time-major.

    A verification utility (slow, one call per perturbation).
    """
    X, U = np.atleast_2d(X), np.atleast_2d(U)
    N = X.shape[0]
    D = np.zeros((N, 0)) if D is None else np.atleast_2d(D)
    out = []
    for Z, which in ((X, 0), (U, 1), (D, 2)):
        n = Z.shape[1]
        J = None
        for k in range(N):
            args = [X[k], U[k], D[k] if D.shape[1] else None]
            for j in range(n):
                ap = [a.copy() if a is not None else None for a in args]
                am = [a.copy() if a is not None else None for a in args]
                zp, zm = Z[k].copy(), Z[k].copy()
                zp[j] += h
                zm[j] -= h
                ap[which], am[which] = zp, zm
                col = (np.asarray(fun(*ap)) - np.asarray(fun(*am))) / (2 * h)
                if J is None:
                    J = np.zeros((N, col.size, n))
                J[k, :, j] = col
        if J is None:
            m = np.asarray(fun(X[0], U[0], D[0] if D.shape[1] else None)).size
            J = np.zeros((N, m, n))
        out.append(J)
    return tuple(out)


def _linearize_stages(model, X, U, D, m: np.ndarray, outputs: bool, fd_step: float) -> LTVTrajectory:
    """:func:`linearize` of the composite stage maps ``f^{m_k}`` (chain rule through the inner steps)."""
    nx, nu, nd = model.nx, model.nu, model.nd
    U = as_batch(U, nu, None, "U")
    N = U.shape[0]
    if m.shape != (N,) or np.any(m < 1):
        raise DimensionError(f"stage_steps must be {N} integers >= 1, got {m.tolist()}")
    X = np.asarray(X, dtype=float)
    if X.shape not in ((N + 1, nx), (N, nx)):
        raise DimensionError(f"X must have shape ({N + 1}, {nx}) or ({N}, {nx}), got {X.shape}")
    D = np.zeros((N, 0)) if nd == 0 else as_batch(D if D is not None else np.zeros(nd), nd, N, "D")
    step = linearize(model, X[:N], U, D, outputs=False, fd_step=fd_step)
    F, A, B, E = step.F.copy(), step.A.copy(), step.B.copy(), step.E.copy()
    for r in range(1, int(m.max())):
        act = np.flatnonzero(m > r)
        s = linearize(model, F[act], U[act], D[act], outputs=False, fd_step=fd_step)
        F[act] = s.F
        A[act] = np.matmul(s.A, A[act])
        B[act] = np.matmul(s.A, B[act]) + s.B
        E[act] = np.matmul(s.A, E[act]) + s.E
    if X.shape[0] == N:
        X = np.vstack([X, F[-1:]])
    c = affine_term(F, A, B, X, U)
    if outputs and model.ny:
        idx = np.minimum(np.arange(N + 1), N - 1)
        Y, Cx, Cu, Cd = (np.asarray(a, dtype=float) for a in model.output_jacobians(X, U[idx], D[idx] if nd else None))
    else:
        Y, Cx, Cu, Cd = _no_outputs(N, nx, nu, nd)
    return LTVTrajectory(X=X, U=np.asarray(U), D=D, F=F, A=A, B=B, E=E, c=c, Y=Y, Cx=Cx, Cu=Cu, Cd=Cd)


def shift_grid(X: np.ndarray, U: np.ndarray, stage_steps: np.ndarray | tuple[int, ...], x0: np.ndarray | None = None,
               steps: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Return the previous plan on a non-uniform grid moved on by ``steps`` model steps.

    The grid is :class:`lmpc.ocp.OCP` ``stage_steps``.  States interpolated linearly in time at the new stage
    boundaries (the last held), inputs (piecewise constant) read at the new stage starts (the last held);
    ``X[0]`` replaced by ``x0`` when given.  With all ``stage_steps`` 1 this is :func:`shift`.
    """
    X = np.asarray(X, dtype=float)
    U = np.asarray(U, dtype=float)
    j, w, w1 = _shift_weights(grid_key(stage_steps), int(steps))
    Xs = w1 * X[j] + w * X[j + 1]
    Us = U[j[:-1]]
    if x0 is not None:
        Xs[0] = x0
    return Xs, Us


@functools.lru_cache(maxsize=32)
def _shift_weights(m: tuple[int, ...], steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the stages ``j`` that the boundaries of a grid fall into after ``steps`` steps, weights ``w``, ``1 - w``."""
    mm = np.asarray(m)
    N = mm.size
    t = np.concatenate([[0], np.cumsum(mm)]).astype(float)
    tn = np.minimum(t + steps, t[-1])
    j = np.clip(np.searchsorted(t, tn, side="right") - 1, 0, N - 1)
    w = np.clip((tn - t[j]) / mm[j], 0.0, 1.0)[:, None]
    w1 = 1.0 - w
    for a in (j, w, w1):        # shared by every caller: read-only
        a.setflags(write=False)
    return j, w, w1
