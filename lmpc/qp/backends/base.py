r"""The backend interface every QP solver in lmpc implements.

A backend solves the quadratic program of :mod:`lmpc.qp.problem` in OSQP form

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z \quad \text{s.t.}\quad l \le A z \le u,

and returns the primal solution :math:`z^\star` and the multipliers :math:`y^\star` of the rows of
:math:`A` in the **OSQP sign convention**: the KKT conditions read

.. math::

    P z^\star + q + A^\top y^\star = 0, \qquad
    y^\star_i > 0 \Rightarrow (A z^\star)_i = u_i, \qquad
    y^\star_i < 0 \Rightarrow (A z^\star)_i = l_i .

Life cycle (the closed loop of a controller)::

    solver = make_solver("osqp", tol="mid")
    solver.setup(qp)            # once per run: the sparsity pattern of P and A is fixed here
    while running:
        ...                     # the transcription writes new values into qp.P.data, qp.A.data, q, l, u
        solver.update(qp)       # values only; a changed pattern raises ConfigurationError
        sol = solver.solve()    # warm-started from the previous solution unless warm_start=False

A failed or inaccurate solve never returns garbage as if it were optimal: :attr:`QPSolution.x` and
:attr:`QPSolution.y` are ``None`` unless the status is ``OPTIMAL`` or ``INACCURATE``; a returned ``x``
holding NaN or inf is reported as ``NUMERICAL_ERROR``.  Problem data holding NaN or inf is not passed to the
solver at all, not even by :meth:`QPSolver.setup` (``NUMERICAL_ERROR``; the workspace is then built at the
first update with clean data), and bounds with ``l > u`` give ``INFEASIBLE``.  An exception raised by the
solver itself in setup, update or solve (e.g. ``osqp.OSQPException``) becomes ``NUMERICAL_ERROR`` with the
exception in ``extras["reason"]`` and the workspace is rebuilt at the next update; programming and
configuration errors propagate (the rule is :func:`lmpc.errors.is_solver_failure`).
"""

from __future__ import annotations

import abc
import time
from typing import Any, ClassVar

import numpy as np

from ...errors import ConfigurationError, DimensionError, is_solver_failure
from ..problem import QPSolution, QuadraticProgram, SolveStatus, tolerance

#: Bounds with an absolute value at or above this are treated as infinite (OSQP uses 1e30).
INFINITY_BOUND = 1e20

_COMMON_OPTIONS = ("tol", "max_iter", "time_limit", "warm_start", "verbose")


class RowSplit:
    r"""A fixed split of the rows :math:`l \le A z \le u` into one-sided blocks.

    Rows are classified once (at setup) from which bounds are finite:

    * ``eq``: :math:`l_i = u_i` finite, written :math:`a_i^\top z = u_i`;
    * ``up``: :math:`u_i` finite (and not an equality), written :math:`a_i^\top z \le u_i`;
    * ``lo``: :math:`l_i` finite (and not an equality), written :math:`-a_i^\top z \le -l_i`.

    A two-sided row appears in both ``up`` and ``lo``; a row with no finite bound is dropped.  The
    conic and cvxpy backends build their problems from this split, so an update is only a value update
    while the classification of every row is unchanged (see :meth:`same_as`).
    """

    def __init__(self, l: np.ndarray, u: np.ndarray) -> None:
        self.key = self.classify(l, u)
        fl, fu, eq = self.key
        self.eq = np.flatnonzero(eq)
        self.up = np.flatnonzero(fu & ~eq)
        self.lo = np.flatnonzero(fl & ~eq)

    @staticmethod
    def classify(l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return the masks ``(finite lower, finite upper, equality)`` of the rows with bounds ``l``, ``u``."""
        fl = np.abs(l) < INFINITY_BOUND
        fu = np.abs(u) < INFINITY_BOUND
        eq = fl & fu & (l == u)
        return fl, fu, eq

    def same_as(self, l: np.ndarray, u: np.ndarray) -> bool:
        """Return whether ``l``/``u`` classify every row as at setup."""
        return all(np.array_equal(a, b) for a, b in zip(self.key, self.classify(l, u)))

    @property
    def sizes(self) -> tuple[int, int, int]:
        """Numbers of equality, upper-bounded and lower-bounded rows."""
        return self.eq.size, self.up.size, self.lo.size

    def rhs(self, l: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Right-hand side of the stacked rows ``[A_eq; A_up; -A_lo] z (=, <=) [u_eq; u_up; -l_lo]``."""
        return np.concatenate([u[self.eq], u[self.up], -l[self.lo]])

    def duals_to_rows(self, z_eq: np.ndarray, z_up: np.ndarray, z_lo: np.ndarray, m: int) -> np.ndarray:
        """Map multipliers of the stacked rows (``z_up, z_lo >= 0``) back to ``y`` of ``l <= A z <= u``."""
        y = np.zeros(m)
        y[self.eq] = z_eq
        y[self.up] += z_up
        y[self.lo] -= z_lo
        return y


class QPSolver(abc.ABC):
    """Abstract QP backend; see the module docstring for the problem, the life cycle and the sign of y.

    Parameters
    ----------
    tol : {"low", "mid", "high"} or float, default "mid"
        Absolute and relative tolerance (presets 1e-3, 1e-6, 1e-9), mapped onto the backend's own
        stopping criteria (documented per backend).
    max_iter : int, optional
        Iteration limit; ``None`` keeps a backend default that suits the tolerance.
    time_limit : float, optional
        Wall-time limit per solve in seconds.  Only for backends with ``supports_time_limit``; others
        raise :class:`~lmpc.errors.ConfigurationError` when one is given.
    warm_start : bool, default True
        Start each solve from the previous solution (or from the point given to :meth:`warm_start`).
        ``False`` resets the iterate before every solve (cold start).  Interior-point backends have no
        warm start and ignore the flag (``supports_warm_start`` is False).
    verbose : bool, default False
        Let the solver print its log.
    **options
        Backend-specific options, listed in the class attribute ``options``; unknown names raise
        :class:`~lmpc.errors.ConfigurationError`.

    Attributes
    ----------
    name : str
        Registry name of the backend (``"osqp"``, ``"qpsolvers:daqp"``...).
    setup_time : float
        Wall time of the last :meth:`setup` in seconds.
    update_time : float
        Wall time of the last :meth:`update` in seconds.
    """

    name: ClassVar[str] = "abstract"
    #: Backend-specific options and their defaults.
    options: ClassVar[dict[str, Any]] = {}
    supports_time_limit: ClassVar[bool] = False
    supports_warm_start: ClassVar[bool] = False
    #: True when :meth:`refine` continues from the last iterate (a first-order method whose iterate carries over)
    supports_refine: ClassVar[bool] = False
    #: True when ``_solve`` returns ``x``/``y`` arrays that are fresh copies owned by the solution
    #: (then :meth:`solve` does not copy them again).
    _owns_solution: ClassVar[bool] = False

    def __init__(self, tol: str | float = "mid", max_iter: int | None = None,
                 time_limit: float | None = None, warm_start: bool = True, verbose: bool = False,
                 **options: Any) -> None:
        unknown = sorted(set(options) - set(self.options))
        if unknown:
            valid = sorted(set(_COMMON_OPTIONS) | set(self.options))
            raise ConfigurationError(
                f"unknown option(s) {unknown} for QP backend {self.name!r}; valid options are {valid}")
        self.tol = tolerance(tol)
        if max_iter is not None and (int(max_iter) != max_iter or max_iter < 1):
            raise ConfigurationError(f"max_iter must be a positive integer, got {max_iter!r}")
        self.max_iter = None if max_iter is None else int(max_iter)
        if time_limit is not None:
            if not self.supports_time_limit:
                raise ConfigurationError(
                    f"QP backend {self.name!r} has no time limit; got time_limit={time_limit!r}")
            if not float(time_limit) > 0:
                raise ConfigurationError(f"time_limit must be > 0 seconds, got {time_limit!r}")
            time_limit = float(time_limit)
        self.time_limit = time_limit
        self.warm_start_enabled = bool(warm_start)
        self.verbose = bool(verbose)
        self.opts: dict[str, Any] = {**self.options, **options}
        self.setup_time = 0.0
        self.update_time = 0.0
        self._qp: QuadraticProgram | None = None
        self._pattern: tuple[np.ndarray, ...] | None = None
        self._x0: np.ndarray | None = None
        self._y0: np.ndarray | None = None
        self._data_issue: tuple[SolveStatus, str] | None = None
        self._needs_setup = True
        self._last_status = SolveStatus.NOT_SOLVED

    # ----------------------------------------------------------------------------------------------
    # public API
    @property
    def is_setup(self) -> bool:
        """Whether a QP has been loaded with :meth:`setup`."""
        return self._qp is not None

    def setup(self, qp: QuadraticProgram) -> None:
        """Build the solver memory for ``qp``; its sparsity pattern is fixed from here on."""
        if not isinstance(qp, QuadraticProgram):
            raise ConfigurationError(f"setup expects a QuadraticProgram, got {type(qp).__name__}")
        self._qp = qp
        self._pattern = self._pattern_of(qp)
        self._x0 = self._y0 = None
        self._last_status = SolveStatus.NOT_SOLVED
        self._data_issue = self._screen(qp)
        # non-finite data never reaches the solver: the workspace is built at the first update with
        # clean data (solve() meanwhile reports the data issue as a status)
        self._needs_setup = True
        if self._data_issue is None:
            self._guarded_setup(qp)

    def _guarded_setup(self, qp: QuadraticProgram) -> None:
        """Run ``_setup`` guarded by the loop's failure rule.

        A solver exception becomes a recorded data issue (``NUMERICAL_ERROR``) and the workspace is rebuilt
        at the next update.
        """
        t0 = time.perf_counter()
        try:
            self._setup(qp)
            self._needs_setup = False
        except Exception as exc:
            if not is_solver_failure(exc):
                raise
            self._data_issue = (SolveStatus.NUMERICAL_ERROR, f"{self.name} setup raised {exc!r}")
        self.setup_time = time.perf_counter() - t0

    def update(self, qp: QuadraticProgram | None = None) -> None:
        """Load new values (``P.data``, ``A.data``, ``q``, ``l``, ``u``) on the pattern given to setup.

        ``qp`` defaults to the program given to :meth:`setup` (updated in place by the transcription).

        Raises
        ------
        ConfigurationError
            If the backend is not set up, or the sparsity pattern of ``P`` or ``A`` changed.
        DimensionError
            If a vector has the wrong length.
        """
        if self._qp is None:
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before update(qp)")
        qp = self._qp if qp is None else qp
        self._check_pattern(qp)
        self._qp = qp
        self._data_issue = self._screen_for_update(qp)
        t0 = time.perf_counter()
        if self._data_issue is None:
            if self._needs_setup:
                self._guarded_setup(qp)
            else:
                try:
                    self._update(qp)
                except Exception as exc:
                    if not is_solver_failure(exc):
                        raise
                    self._data_issue = (SolveStatus.NUMERICAL_ERROR, f"{self.name} update raised {exc!r}")
                    self._needs_setup = True
        self.update_time = time.perf_counter() - t0

    def load(self, qp: QuadraticProgram) -> None:
        """:meth:`setup` on the first call, :meth:`update` afterwards."""
        if self._qp is None:
            self.setup(qp)
        else:
            self.update(qp)

    def warm_start(self, x: np.ndarray | None = None, y: np.ndarray | None = None) -> None:
        """Start the next solve from primal ``x`` and/or dual ``y`` (OSQP sign convention).

        Ignored by backends without a warm start (``supports_warm_start`` False).
        """
        if self._qp is None:
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before warm_start")
        if x is not None:
            x = np.asarray(x, dtype=float).reshape(-1)
            if x.shape != (self._qp.n,):
                raise DimensionError(f"warm_start x must have shape ({self._qp.n},), got {x.shape}")
        if y is not None:
            y = np.asarray(y, dtype=float).reshape(-1)
            if y.shape != (self._qp.m,):
                raise DimensionError(f"warm_start y must have shape ({self._qp.m},), got {y.shape}")
        self._x0, self._y0 = x, y

    def solve(self) -> QPSolution:
        """Solve the loaded program; see :class:`~lmpc.qp.problem.QPSolution` for the fields."""
        if self._qp is None:
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before solve()")
        if self._data_issue is not None:
            status, reason = self._data_issue
            sol = QPSolution(status=status, extras={"reason": reason})
        else:
            t0 = time.perf_counter()
            try:
                sol = self._solve()
            except Exception as exc:     # e.g. osqp.OSQPException, a plain Exception: a status, not a crash
                if not is_solver_failure(exc):
                    raise
                sol = QPSolution(status=SolveStatus.NUMERICAL_ERROR,
                                 extras={"reason": f"{self.name} solve raised {exc!r}", "exception": repr(exc)})
                self._needs_setup = True     # the workspace may be corrupt: rebuild it at the next update
            wall = time.perf_counter() - t0
            if not sol.solve_time:
                sol.solve_time = wall
            sol.extras.setdefault("wall_time", wall)
        self._x0 = self._y0 = None
        sol = self._sanitize(sol)
        sol.backend = self.name
        sol.setup_time = self.setup_time
        sol.extras.setdefault("update_time", self.update_time)
        self._last_status = sol.status
        return sol

    def refine(self, tol: str | float) -> QPSolution | None:
        """Solve the loaded program again from the last iterate at the tolerance ``tol``, then restore the tolerance.

        Accuracy on demand for a controller that runs at a loose tolerance: a warm-started first-order
        backend (``supports_refine``: OSQP) continues its iterations to the tighter tolerance.  Returns
        None for the other backends (an interior-point or active-set backend already solves to its own
        tolerance every time).
        """
        if not self.supports_refine or self._qp is None:
            return None
        old = self.tol
        self._set_tolerance(tolerance(tol))
        try:
            return self.solve()
        finally:
            self._set_tolerance(old)

    def _set_tolerance(self, tol: float) -> None:
        """Change the tolerance of the existing workspace (backends with ``supports_refine``)."""
        raise NotImplementedError(f"QP backend {self.name!r} cannot change its tolerance in place")

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, tol={self.tol:g}, max_iter={self.max_iter}, "
                f"time_limit={self.time_limit}, warm_start={self.warm_start_enabled})")

    # ----------------------------------------------------------------------------------------------
    # to implement
    @abc.abstractmethod
    def _setup(self, qp: QuadraticProgram) -> None:
        """Create the solver memory."""

    @abc.abstractmethod
    def _update(self, qp: QuadraticProgram) -> None:
        """Load new values on the fixed pattern (the pattern is already checked)."""

    @abc.abstractmethod
    def _solve(self) -> QPSolution:
        """Solve; may return x/y with any status (they are sanitized by :meth:`solve`)."""

    # ----------------------------------------------------------------------------------------------
    # helpers
    def _pattern_of(self, qp: QuadraticProgram) -> tuple[np.ndarray, ...]:
        # the index arrays themselves, to recognise the in-place update of the same matrices cheaply
        self._pattern_refs = (qp.P.indptr, qp.P.indices, qp.A.indptr, qp.A.indices)
        return (qp.P.shape, qp.P.indptr.copy(), qp.P.indices.copy(),
                qp.A.shape, qp.A.indptr.copy(), qp.A.indices.copy())

    def _check_pattern(self, qp: QuadraticProgram) -> None:
        """Check that the shapes and the ``indptr``/``indices`` are those seen at setup.

        When ``P`` and ``A`` still hold the very index arrays seen at setup (the transcription
        writes ``.data`` in place), the element-wise comparison is skipped.
        """
        if self._pattern is None:
            raise ConfigurationError(f"QP backend {self.name!r}: call setup(qp) before update()")
        Ps, Pp, Pi, As, Ap, Ai = self._pattern
        r = self._pattern_refs
        same_arrays = (qp.P.indptr is r[0] and qp.P.indices is r[1] and qp.A.indptr is r[2]
                       and qp.A.indices is r[3] and qp.P.shape == Ps and qp.A.shape == As
                       and Pi.size == r[1].size and Ai.size == r[3].size)
        for label, shape, indptr, indices, M in (("P", Ps, Pp, Pi, qp.P), ("A", As, Ap, Ai, qp.A)):
            if same_arrays:
                break
            if M.shape != shape:
                raise ConfigurationError(
                    f"QP backend {self.name!r}: shape of {label} changed from {shape} to {M.shape}; "
                    "call setup(qp) for a new problem")
            if not (np.array_equal(M.indptr, indptr) and np.array_equal(M.indices, indices)):
                raise ConfigurationError(
                    f"QP backend {self.name!r}: the sparsity pattern of {label} changed since setup "
                    f"(nnz {indices.size} -> {M.indices.size}); keep explicit zeros in the pattern or "
                    "call setup(qp) again")
        n, m = Ps[0], As[0]
        for label, v, k in (("q", qp.q, n), ("l", qp.l, m), ("u", qp.u, m)):
            if v.shape != (k,):
                raise DimensionError(f"QP backend {self.name!r}: {label} must have shape ({k},), got {v.shape}")

    def _screen_for_update(self, qp: QuadraticProgram) -> tuple[SolveStatus, str] | None:
        """Return the data screen of :meth:`update`.

        A backend that knows which matrices are unchanged since data that passed the screen may skip them (:meth:`_screen` with ``check_P``/``check_A``).
        """
        return self._screen(qp)

    @staticmethod
    def _screen(qp: QuadraticProgram, check_P: bool = True, check_A: bool = True) -> tuple[SolveStatus, str] | None:
        """Return data that must not reach a solver: NaN anywhere, or l > u.

        ``check_P=False`` / ``check_A=False`` skip a matrix whose values are known to be those of data already screened.
        """
        # fast path: a finite sum means no NaN/inf (an overflowing sum falls through to the detail)
        add = np.add.reduce
        total = float(add(qp.q))
        if check_P:
            total += float(add(qp.P.data))
        if check_A:
            total += float(add(qp.A.data))
        if total != total or abs(total) == np.inf:
            for label, v in (("P.data", qp.P.data), ("A.data", qp.A.data), ("q", qp.q)):
                if np.isnan(v).any():
                    return SolveStatus.NUMERICAL_ERROR, f"NaN in {label}"
            for label, v in (("P.data", qp.P.data), ("A.data", qp.A.data), ("q", qp.q)):
                if not np.isfinite(v).all():
                    return SolveStatus.NUMERICAL_ERROR, f"inf in {label}"
        # fast path: l <= u everywhere excludes NaN in l and u and crossed bounds (one comparison)
        if np.less_equal(qp.l, qp.u).all():
            return None
        if np.isnan(qp.l).any() or np.isnan(qp.u).any():
            return SolveStatus.NUMERICAL_ERROR, "NaN in " + ("l" if np.isnan(qp.l).any() else "u")
        if (qp.l > qp.u).any():
            bad = np.flatnonzero(qp.l > qp.u)
            i = int(bad[0])
            return SolveStatus.INFEASIBLE, f"l[{i}] = {qp.l[i]} > u[{i}] = {qp.u[i]}"
        return None

    def _sanitize(self, sol: QPSolution) -> QPSolution:
        if sol.status in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            if sol.x is None or not _all_finite(sol.x) or (sol.y is not None and not _all_finite(sol.y)):
                sol.extras["reason"] = f"{sol.status.value} status with a non-finite solution vector"
                sol.status = SolveStatus.NUMERICAL_ERROR
        if sol.status not in (SolveStatus.OPTIMAL, SolveStatus.INACCURATE):
            sol.x = sol.y = None
            sol.objective = float("nan")
        elif not self._owns_solution:
            sol.x = np.array(sol.x, dtype=float, copy=True)
            if sol.y is not None:
                sol.y = np.array(sol.y, dtype=float, copy=True)
        return sol


def _all_finite(v) -> bool:
    """Return whether every entry is finite; a finite sum proves it (the element-wise test only otherwise)."""
    v = np.asarray(v, dtype=float)
    t = float(np.add.reduce(v, axis=None))
    return (t - t == 0.0) or bool(np.isfinite(v).all())


def extra_requirements() -> dict[str, set[str]]:
    """Lmpc's optional extras -> the (lower-case) distribution names they install, from the package metadata."""
    import re
    from importlib.metadata import PackageNotFoundError, requires

    try:
        reqs = requires("diesel-lmpc") or []
    except PackageNotFoundError:  # pragma: no cover - a source tree that was never installed
        return {}
    out: dict[str, set[str]] = {}
    for r in reqs:
        m = re.search(r"""extra\s*==\s*["']([^"']+)["']""", r)
        if m:
            dist = re.match(r"[A-Za-z0-9_.\-]+", r)
            if dist is not None:
                out.setdefault(m.group(1), set()).add(dist.group(0).lower().replace("_", "-"))
    return out


def install_hint(distribution: str, extra: str | None = None) -> str:
    """Return how to install ``distribution``.

    By its own name (works anywhere), and -- when one of lmpc's extras really contains it -- the extra,
    spelled for a clone (``pip install -e ".[extra]"``).
    """
    dist = distribution.lower().replace("_", "-")
    hint = f"pip install {distribution}"
    extras = extra_requirements()
    if extra and dist in extras.get(extra, set()):
        hint += f' (or, from a clone of lmpc, all of its [{extra}] extra: pip install -e ".[{extra}]")'
    return hint


def import_solver(module: str, extra: str | None, backend: str, distribution: str | None = None):
    """Import a solver package lazily; raise SolverNotFound with the pip command when it is missing.

    The message names lmpc's extra that contains it, if any.  ``distribution`` is the pip name when it differs from ``module``.
    """
    import importlib

    from ...errors import SolverNotFound

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        hint = install_hint(distribution or module, extra) if extra \
            else f"pip install {distribution or module}, a core dependency of lmpc"
        raise SolverNotFound(
            f"QP backend {backend!r} needs the package {module!r}, which is not installed; "
            f"install it with: {hint}") from exc


def mapped_options(names: dict, tol: float, max_iter: int | None, time_limit: float | None) -> dict:
    """Return the solver keyword arguments from a backend's option-name table.

    The table is ``{"tol": (...), "max_iter": (...), "time_limit": (...)}``: every name of a setting gets its
    value (settings that are ``None`` are left out).
    """
    kw: dict = {}
    for setting, value in (("tol", tol), ("max_iter", max_iter), ("time_limit", time_limit)):
        if value is not None:
            for key in names.get(setting, ()):
                kw[key] = value
    return kw
