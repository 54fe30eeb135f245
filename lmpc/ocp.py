r"""One description of a finite-horizon optimal control problem, shared by the QP controllers and IPOPT.

An :class:`OCP` describes

.. math::

    \min_{x,u,\varepsilon,t}\; \sum_{\text{terms}} \sum_{k \in K_\text{term}} \ell_\text{term}(x_k, u_k, y_k)
      + \sum_{k=0}^{N-1} \Delta u_k^\top R\, \Delta u_k

    \text{s.t.}\quad x_0 = \hat x_0,\quad \text{dynamics (positional or velocity form)},\quad
    \underline u_k \le u_k \le \overline u_k,\quad \underline{\Delta u}_k \le \Delta u_k \le \overline{\Delta u}_k,

    \underline g_k \le G z_k + g_k \le \overline g_k\ \text{(hard)},\qquad
    \underline s_k - \varepsilon_k \le S z_k + s_k \le \overline s_k + \varepsilon_k,\ \varepsilon_k \ge 0
    \ \text{(soft)},

with :math:`z_k = (x_k, u_k, y_k)`, :math:`y_k = h(x_k, u_k, d_k)`, :math:`\Delta u_k = u_k - u_{k-1}` and
:math:`u_{-1} = u_\text{prev}`.  Cost terms are quadratic :math:`(Gz_k+g_k)^\top W (Gz_k+g_k)`, linear
:math:`\mathbf 1^\top(Gz_k+g_k)`, 1-norm :math:`\sum_i w_i |G_i z_k + g_{k,i}|` (an LP epigraph
:math:`t \ge \pm(\cdot)`) and soft-bound penalties :math:`\zeta^\top \varepsilon_k + \varepsilon_k^\top
\mathrm{diag}(\rho)\varepsilon_k`.  Quadratic, 1-norm and soft-bound terms take per-step weights
(``step_weights`` :math:`\sigma_k`: the weight or penalties at step ``k`` times :math:`\sigma_k`), one term for a
time-varying weight such as a quadrature of a continuous-time cost over a non-uniform grid.

Stages.  Step ``k`` runs over ``0..N``; at ``k = N`` (terminal) the input and the disturbance are those of
step ``N-1`` held (``u_N := u_{N-1}``, ``d_N := d_{N-1}``).  Every term has a set of steps ``K``: by
default ``0..N-1`` for expressions of ``u`` only and ``1..N`` for expressions involving ``x`` or ``y``
(``x_0`` is measured, so costs on it are constant and constraints on it cannot be enforced).  Pass
``steps="stage"`` (``0..N-1``), ``"path"`` (``1..N``), ``"all"`` (``0..N``), ``"terminal"`` (``N``) or a
sequence of ints.

Dynamics.  ``form="positional"``: :math:`x_{k+1} = f(x_k,u_k,d_k)`.  ``form="velocity"`` (rate-based):
:math:`x_{k+1} - x_k = f(x_k,u_k,d_k) - f(x_{k-1},u_{k-1},d_{k-1})` with the measured previous state,
input and disturbance :math:`x_{-1}, u_{-1}, d_{-1}`; it equals the positional form with the constant bias
:math:`b = \hat x_0 - f(x_{-1},u_{-1},d_{-1})` added, which makes tracking offset-free under model
mismatch.  Its linearization is :math:`x_{k+1}-x_k = A_k(x_k-x_{k-1}) + B_k(u_k-u_{k-1}) + E_k(d_k-d_{k-1})`.

Time grid (move blocking).  ``stage_steps = (m_0, ..., m_{N-1})`` (default all 1) lets stage ``k`` span
:math:`m_k` model steps with its input and disturbance held: :math:`x_{k+1} = f^{m_k}(x_k, u_k, d_k)`
(the model applied :math:`m_k` times).  Stage ``k`` starts at :math:`t_k = \mathrm{dt}\sum_{j<k} m_j`
(:attr:`OCP.stage_times`), so a few stages of growing length cover a long horizon with a small QP.  Costs
and constraints act at the stage boundaries; :math:`\Delta u_k = u_k - u_{k-1}` is the jump between two
stages (it happens within one model step, so rate bounds keep their per-step meaning).  The problem equals
the uniform one over :math:`\sum_k m_k` steps with the inputs blocked (equal within each stage) and the
costs/constraints kept at the boundaries only (tested).  Only the positional form accepts stages longer than
one step.  The QP transcriptions take the stage Jacobians from :func:`lmpc.linearize.linearize` with
``stage_steps`` (chained through the steps); :class:`lmpc.nmpc.NMPC` composes :math:`f` symbolically.

Parameters.  Any time-varying value (a reference, a bound, the constant of an affine expression) is a
constant, an array over the horizon, or a :class:`Param` whose value is given at solve time.  Values are
indexed by the absolute step: shape ``(N+1, m)``, ``(N, m)`` (last row held for step ``N``), ``(m,)`` or a
scalar.  Reserved runtime parameters: ``x0`` (nx,), ``u_prev`` (nu,), ``d`` ((N, nd) or (nd,)), and for the
velocity form ``x_prev`` (nx,) and ``d_prev`` (nd,).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import ConfigurationError, DimensionError
from .models import DiscreteModel

if TYPE_CHECKING:  # pragma: no cover
    from .status import SolveStatus

__all__ = ["OCP", "Affine", "Param", "OCPSolution", "RESERVED_PARAMETERS"]

RESERVED_PARAMETERS = ("x0", "u_prev", "x_prev", "d", "d_prev")
FORMS = ("positional", "velocity")


@dataclass(frozen=True)
class Param:
    """A named parameter whose value is supplied at solve time; the value used is ``scale * params[name]``."""

    name: str
    scale: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ConfigurationError(f"Param name must be a non-empty string, got {self.name!r}")
        if self.name in RESERVED_PARAMETERS:
            raise ConfigurationError(f"Param name {self.name!r} is reserved; reserved names: {RESERVED_PARAMETERS}")

    def __neg__(self) -> Param:
        return Param(self.name, -self.scale)

    def __mul__(self, other: float) -> Param:
        return Param(self.name, self.scale * float(other))

    __rmul__ = __mul__


@dataclass
class Affine:
    r"""An affine expression :math:`e(z) = G_x x + G_u u + G_y y + g` with ``m`` rows.

    Coefficients are ``(m, nx)``, ``(m, nu)``, ``(m, ny)`` arrays (a 1-D array is one row); omitted ones are
    zero.  ``const`` is a scalar, an array over the horizon or a :class:`Param` (see the module docstring).
    """

    x: Any = None
    u: Any = None
    y: Any = None
    const: Any = 0.0

    @staticmethod
    def select(on: str, index: Sequence[int] | int | None, n: int, const: Any = 0.0) -> Affine:
        """Return the expression ``s[index] + const`` for ``s`` one of ``x``, ``u``, ``y`` of size ``n``."""
        idx = np.arange(n) if index is None else np.atleast_1d(np.asarray(index, dtype=int))
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            raise ConfigurationError(f"index {list(idx)} out of range for {on!r} of size {n}")
        M = np.zeros((idx.size, n))
        M[np.arange(idx.size), idx] = 1.0
        return Affine(**{on: M}, const=const)


@dataclass
class _Expr:
    """An Affine normalized to a model's dimensions, with its steps."""

    Gx: np.ndarray
    Gu: np.ndarray
    Gy: np.ndarray
    const: Any
    steps: np.ndarray

    @property
    def m(self) -> int:
        return self.Gx.shape[0]

    @property
    def uses_y(self) -> bool:
        return bool(np.any(self.Gy != 0))


@dataclass
class Term:
    """One cost or constraint term (internal representation, exposed read-only as ``OCP.terms``)."""

    kind: str            # "quadratic", "linear", "l1", "bound", "soft"
    name: str
    expr: _Expr
    weight: np.ndarray | None = None      # W (m, m) for quadratic, w (m,) for l1
    lower: Any = None                      # bound specs
    upper: Any = None
    linear: np.ndarray | None = None       # soft-bound penalties (m,)
    quadratic: np.ndarray | None = None
    step_weights: np.ndarray | None = None  # (len(steps),) factors of the weight / penalties per step (None: all 1)

    def step_weight(self, name: str = "weight", *, expand: bool = True) -> np.ndarray:
        """Return the array field ``name`` at each step of the term: ``(len(steps),) + shape`` (``step_weights`` applied).

        ``(len(steps), m, m)`` for a quadratic term's weight, ``(len(steps), m)`` for a 1-norm's weight and a soft
        bound's ``linear`` and ``quadratic`` penalties.  ``expand=False``: the field as set (one for every step) when
        the term has no step weights, for products that broadcast over the steps.
        """
        W = self.array(name)
        if not expand and self.step_weights is None:
            return W
        s = np.ones(self.expr.steps.size) if self.step_weights is None else self.step_weights
        return s.reshape((-1,) + (1,) * W.ndim) * W

    def array(self, name: str) -> np.ndarray:
        """Return the array field ``name`` (``weight``, ``linear`` or ``quadratic``) that this kind of term sets."""
        a = getattr(self, name)
        if a is None:
            raise ConfigurationError(f"term {self.name!r} ({self.kind}) has no {name}")
        return a


@dataclass
class OCPSolution:
    """A solution of an OCP read back as trajectories.

    ``x`` (N+1, nx), ``u`` (N, nu); ``slacks[name]`` and ``epigraph[name]`` are ``(len(steps), m)`` arrays of
    the soft-bound slacks and the 1-norm epigraph variables of each term.  ``x``/``u`` are ``None`` when the
    solver returned no usable point.
    """

    status: SolveStatus
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    slacks: dict[str, np.ndarray] = field(default_factory=dict)
    epigraph: dict[str, np.ndarray] = field(default_factory=dict)
    objective: float = float("nan")
    iterations: int = 0
    solve_time: float = 0.0
    backend: str = ""
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        """Whether the solver reported success and returned a primal solution."""
        return bool(getattr(self.status, "ok", False)) and self.x is not None


def _finite_matrix(M: Any, shape: tuple[int, int], name: str) -> np.ndarray:
    a = np.asarray(M, dtype=float)
    if a.ndim == 1 and shape[0] == 1:
        a = a.reshape(1, -1)
    if a.shape != shape:
        raise DimensionError(f"{name} must have shape {shape}, got {np.shape(M)}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"{name} must be finite")
    return a


def _weight_matrix(W: Any, m: int, name: str) -> np.ndarray:
    a = np.asarray(W, dtype=float)
    if a.ndim == 0:
        a = np.full(m, float(a))
    if a.ndim == 1:
        if a.shape != (m,):
            raise DimensionError(f"{name} must be a scalar, a ({m},) vector or an ({m}, {m}) matrix, got shape {a.shape}")
        if np.any(a < 0) or not np.all(np.isfinite(a)):
            raise ConfigurationError(f"{name} must be finite and >= 0, got {a.tolist()}")
        return np.diag(a)
    if a.shape != (m, m):
        raise DimensionError(f"{name} must be a scalar, a ({m},) vector or an ({m}, {m}) matrix, got shape {a.shape}")
    if not np.all(np.isfinite(a)) or not np.allclose(a, a.T, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ConfigurationError(f"{name} must be finite and symmetric")
    ev = np.linalg.eigvalsh(a)
    if ev.min() < -1e-10 * max(1.0, abs(ev.max())):
        raise ConfigurationError(f"{name} must be positive semidefinite, smallest eigenvalue {ev.min():.3g}")
    return a


def _nonneg_vector(v: Any, m: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    a = np.full(m, float(a)) if a.ndim == 0 else a.reshape(-1)
    if a.shape != (m,):
        raise DimensionError(f"{name} must be a scalar or a ({m},) vector, got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ConfigurationError(f"{name} must be finite and >= 0, got {a.tolist()}")
    return a


def _step_weights(v: Any, steps: np.ndarray, N: int, name: str) -> np.ndarray | None:
    """Return per-step weight factors aligned with ``steps`` from one value per step of the term or per step 0..N."""
    if v is None:
        return None
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape == (N + 1,) and steps.size != N + 1:
        a = a[steps]
    if a.shape != (steps.size,):
        raise DimensionError(f"{name} must have one value per step of the term ({steps.size}) or per step 0..{N} "
                             f"({N + 1}), got shape {np.shape(v)}")
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ConfigurationError(f"{name} must be finite and >= 0, got {a.tolist()}")
    return a


def resolve_value(spec: Any, m: int, N: int, params: Mapping[str, Any] | None, what: str) -> np.ndarray:
    """Return a step-indexed value as an ``(N+1, m)`` array (see the module docstring for accepted shapes)."""
    scale = 1.0
    if isinstance(spec, Param):
        if params is None or spec.name not in params:
            raise ConfigurationError(f"parameter {spec.name!r} (used by {what}) has no value; pass it in params")
        scale = spec.scale
        spec = params[spec.name]
    a = np.asarray(spec, dtype=float)
    if a.ndim == 0:
        out = np.full((N + 1, m), float(a))
    elif a.ndim == 1 and a.shape[0] == m:
        out = np.broadcast_to(a, (N + 1, m)).copy()
    elif a.ndim == 1 and m == 1 and a.shape[0] in (N, N + 1):
        out = np.empty((N + 1, 1))
        out[: a.shape[0], 0] = a
        out[N:, 0] = a[-1]
    elif a.ndim == 2 and a.shape[1] == m and a.shape[0] in (N, N + 1):
        out = np.empty((N + 1, m))
        out[: a.shape[0]] = a
        out[N:] = a[-1]
    else:
        raise DimensionError(f"{what} must be a scalar or have shape ({m},), ({N}, {m}) or ({N + 1}, {m}), "
                             f"got {a.shape}")
    if np.any(np.isnan(out)):
        raise ConfigurationError(f"{what} contains NaN")
    return out * scale if scale != 1.0 else out


def _spec_is_constant(spec: Any) -> bool:
    return not isinstance(spec, Param)


class OCP:
    """A finite-horizon optimal control problem; the formulation is in the module docstring.

    Parameters
    ----------
    model : DiscreteModel
    N : int
        Horizon (number of input moves).
    dt : float
        Sample time [s] (informational: the model is discrete).
    form : {"positional", "velocity"}
        Dynamics form (see the module docstring).
    name : str
    stage_steps : sequence of N ints >= 1, optional
        Model steps per stage (non-uniform time grid / move blocking, see the module docstring); default
        one step per stage.

    Examples
    --------
    >>> ocp = OCP(model, N=10, dt=0.1, form="velocity")                         # doctest: +SKIP
    >>> ocp.add_tracking("u", [1.0, 1.0, 0.0], reference=Param("u_ref"))      # doctest: +SKIP
    >>> ocp.add_l1(Affine(u=[0, 0, -1], const=Param("w_trg")), weight=0.5)   # doctest: +SKIP
    >>> ocp.add_soft_bound(Affine(x=[0, 1]), upper=Param("soot_lim"), linear=100.0)  # doctest: +SKIP
    """

    def __init__(self, model: DiscreteModel, N: int, dt: float, *, form: str = "positional",
                 name: str = "ocp", stage_steps: Sequence[int] | None = None) -> None:
        for attr in ("nx", "nu", "nd", "ny", "jacobians", "output_jacobians", "to_casadi"):
            if not hasattr(model, attr):
                raise ConfigurationError(f"model must implement the DiscreteModel protocol; missing {attr!r}")
        if not isinstance(N, int | np.integer) or isinstance(N, bool) or N < 1:
            raise ConfigurationError(f"N must be an integer >= 1, got {N!r}")
        if not (np.isfinite(dt) and dt > 0):
            raise ConfigurationError(f"dt must be finite and > 0, got {dt!r}")
        if form not in FORMS:
            raise ConfigurationError(f"form must be one of {FORMS}, got {form!r}")
        self.model = model
        self.N = int(N)
        self.dt = float(dt)
        self.stage_steps = _stage_steps(stage_steps, self.N, form)
        self.form = form
        self.name = name
        self.nx, self.nu, self.nd, self.ny = int(model.nx), int(model.nu), int(model.nd), int(model.ny)
        self.terms: list[Term] = []
        self.R: np.ndarray | None = None
        self.input_lower: Any = -np.inf
        self.input_upper: Any = np.inf
        self.rate_lower: Any = None
        self.rate_upper: Any = None

    # ------------------------------------------------------------------ time grid
    @property
    def uniform(self) -> bool:
        """True when every stage is one model step (no move blocking / non-uniform grid)."""
        return bool(np.all(self.stage_steps == 1))

    @property
    def stage_times(self) -> np.ndarray:
        """Times [s] of the stage boundaries ``t_k = dt * sum_{j<k} m_j``, ``k = 0..N`` (``t_N`` = horizon)."""
        return self.dt * np.concatenate([[0], np.cumsum(self.stage_steps)])

    @property
    def horizon_steps(self) -> int:
        """Model steps spanned by the horizon, ``sum_k m_k``."""
        return int(self.stage_steps.sum())

    # ------------------------------------------------------------------ helpers
    def _steps(self, steps: Any, uses_state: bool, what: str) -> np.ndarray:
        N = self.N
        if steps is None:
            steps = "path" if uses_state else "stage"
        if isinstance(steps, str):
            table = {"stage": range(0, N), "path": range(1, N + 1), "all": range(0, N + 1), "terminal": [N]}
            if steps not in table:
                raise ConfigurationError(f"steps of {what} must be one of {sorted(table)} or ints, got {steps!r}")
            return np.asarray(list(table[steps]), dtype=int)
        s = np.unique(np.atleast_1d(np.asarray(steps, dtype=int)))
        if s.size == 0 or s.min() < 0 or s.max() > N:
            raise ConfigurationError(f"steps of {what} must be a non-empty subset of 0..{N}, got {list(s)}")
        return s

    def _expr(self, e: Affine, steps: Any, what: str) -> _Expr:
        if not isinstance(e, Affine):
            raise ConfigurationError(f"{what} expects an Affine expression, got {type(e).__name__}")
        given = [a for a in (e.x, e.u, e.y) if a is not None]
        if not given:
            raise ConfigurationError(f"{what}: the expression must involve at least one of x, u, y")
        first = np.asarray(given[0], dtype=float)
        m = 1 if first.ndim <= 1 else first.shape[0]
        Gx = np.zeros((m, self.nx)) if e.x is None else _finite_matrix(e.x, (m, self.nx), f"{what}: x coefficients")
        Gu = np.zeros((m, self.nu)) if e.u is None else _finite_matrix(e.u, (m, self.nu), f"{what}: u coefficients")
        Gy = np.zeros((m, self.ny)) if e.y is None else _finite_matrix(e.y, (m, self.ny), f"{what}: y coefficients")
        uses_state = bool(np.any(Gx) or np.any(Gy))
        st = self._steps(steps, uses_state, what)
        if _spec_is_constant(e.const):
            resolve_value(e.const, m, self.N, None, f"{what}: const")  # shape check now
        return _Expr(Gx, Gu, Gy, e.const, st)

    def _name(self, name: str | None, kind: str) -> str:
        if name is None:
            name = f"{kind}{sum(t.kind == kind for t in self.terms)}"
        if any(t.name == name for t in self.terms):
            raise ConfigurationError(f"a term named {name!r} already exists")
        return name

    def _check_bounds(self, lower: Any, upper: Any, m: int, what: str) -> None:
        if _spec_is_constant(lower) and _spec_is_constant(upper):
            lo = resolve_value(lower, m, self.N, None, f"{what}: lower")
            hi = resolve_value(upper, m, self.N, None, f"{what}: upper")
            bad = np.argwhere(lo > hi)
            if bad.size:
                k, i = bad[0]
                raise ConfigurationError(f"{what}: infeasible bounds at step {k}, row {i}: lower {lo[k, i]} > "
                                         f"upper {hi[k, i]}")
        else:
            for spec, side in ((lower, "lower"), (upper, "upper")):
                if _spec_is_constant(spec):
                    resolve_value(spec, m, self.N, None, f"{what}: {side}")

    # ------------------------------------------------------------------ costs
    def add_quadratic(self, expr: Affine, weight: Any, *, steps: Any = None, step_weights: Any = None,
                      name: str | None = None) -> Term:
        r"""Add :math:`\sum_{k\in K} \sigma_k e_k^\top W e_k` with :math:`e_k = Gz_k + g_k`; ``W`` PSD (scalar, diagonal or full).

        ``step_weights`` (:math:`\sigma_k \ge 0`, default 1): one factor per step of the term (in increasing step
        order) or per step ``0..N`` -- time-varying weights in one term, e.g. a quadrature of a continuous-time cost
        over a non-uniform grid (:attr:`stage_times`) or a discount.
        """
        nm = self._name(name, "quadratic")
        ex = self._expr(expr, steps, f"quadratic term {nm!r}")
        W = _weight_matrix(weight, ex.m, f"weight of quadratic term {nm!r}")
        t = Term("quadratic", nm, ex, weight=W,
                 step_weights=_step_weights(step_weights, ex.steps, self.N, f"step_weights of term {nm!r}"))
        self.terms.append(t)
        return t

    def add_tracking(self, on: str, weight: Any, reference: Any = 0.0, *, index: Any = None,
                     steps: Any = None, step_weights: Any = None, name: str | None = None) -> Term:
        r"""Add :math:`\sum_{k\in K} \sigma_k (s_k - r_k)^\top W (s_k - r_k)` for ``s`` = ``x``, ``u`` or ``y`` (``s[index]``).

        ``step_weights`` as in :meth:`add_quadratic`.
        """
        n = self._dim(on)
        if isinstance(reference, Param):
            const: Any = -reference
        else:
            const = -np.asarray(reference, dtype=float)
        return self.add_quadratic(Affine.select(on, index, n, const), weight, steps=steps,
                                  step_weights=step_weights, name=name)

    def add_linear(self, on: str, weight: Any, *, index: Any = None, steps: Any = None,
                   name: str | None = None) -> Term:
        r"""Add the linear cost :math:`\sum_{k\in K} w^\top s_k` for ``s`` = ``x``, ``u`` or ``y`` (``s[index]``)."""
        n = self._dim(on)
        sel = Affine.select(on, index, n)
        M = np.asarray(getattr(sel, on))
        w = np.asarray(weight, dtype=float)
        w = np.full(M.shape[0], float(w)) if w.ndim == 0 else w.reshape(-1)
        if w.shape != (M.shape[0],) or not np.all(np.isfinite(w)):
            raise DimensionError(f"weight of linear term must be finite with shape ({M.shape[0]},), got {np.shape(weight)}")
        nm = self._name(name, "linear")
        ex = self._expr(Affine(**{on: (w @ M).reshape(1, -1)}), steps, f"linear term {nm!r}")
        t = Term("linear", nm, ex)
        self.terms.append(t)
        return t

    def add_l1(self, expr: Affine, weight: Any = 1.0, *, steps: Any = None, step_weights: Any = None,
               name: str | None = None) -> Term:
        r"""Add :math:`\sum_{k\in K}\sigma_k\sum_i w_i\,|G_i z_k + g_{k,i}|` (transcribed as an LP epigraph), ``w >= 0``.

        ``step_weights`` as in :meth:`add_quadratic`.
        """
        nm = self._name(name, "l1")
        ex = self._expr(expr, steps, f"l1 term {nm!r}")
        w = _nonneg_vector(weight, ex.m, f"weight of l1 term {nm!r}")
        t = Term("l1", nm, ex, weight=w,
                 step_weights=_step_weights(step_weights, ex.steps, self.N, f"step_weights of term {nm!r}"))
        self.terms.append(t)
        return t

    def set_rate_penalty(self, R: Any) -> None:
        r"""Set :math:`\sum_{k=0}^{N-1}\Delta u_k^\top R\,\Delta u_k`, :math:`\Delta u_0 = u_0 - u_\text{prev}`; ``R`` PSD."""
        self.R = _weight_matrix(R, self.nu, "rate penalty R")

    # ------------------------------------------------------------------ constraints
    def set_input_bounds(self, lower: Any = -np.inf, upper: Any = np.inf) -> None:
        r""":math:`\underline u_k \le u_k \le \overline u_k`, ``k = 0..N-1``; constants, ``(N, nu)`` arrays or Params."""
        self._check_bounds(lower, upper, self.nu, "input bounds")
        self.input_lower, self.input_upper = lower, upper

    def set_rate_bounds(self, lower: Any = -np.inf, upper: Any = np.inf) -> None:
        r""":math:`\underline{\Delta u}_k \le u_k - u_{k-1} \le \overline{\Delta u}_k`, ``k = 0..N-1``."""
        self._check_bounds(lower, upper, self.nu, "rate bounds")
        self.rate_lower, self.rate_upper = lower, upper

    def add_bound(self, expr: Affine, lower: Any = -np.inf, upper: Any = np.inf, *, steps: Any = None,
                  name: str | None = None) -> Term:
        r"""Hard affine bound :math:`\underline g_k \le G z_k + g_k \le \overline g_k` for ``k`` in ``steps``."""
        nm = self._name(name, "bound")
        ex = self._expr(expr, steps, f"bound {nm!r}")
        self._check_bounds(lower, upper, ex.m, f"bound {nm!r}")
        t = Term("bound", nm, ex, lower=lower, upper=upper)
        self.terms.append(t)
        return t

    def add_soft_bound(self, expr: Affine, lower: Any = -np.inf, upper: Any = np.inf, *, linear: Any = 0.0,
                       quadratic: Any = 0.0, steps: Any = None, step_weights: Any = None,
                       name: str | None = None) -> Term:
        r"""Add a soft bound on ``expr`` with a linear and a quadratic penalty on the violation; return the term.

        :math:`\underline s_k - \varepsilon_k \le S z_k + s_k \le \overline s_k + \varepsilon_k`,
        :math:`\varepsilon_k \ge 0`, with cost :math:`\sigma_k(\zeta^\top\varepsilon_k + \varepsilon_k^\top\mathrm{diag}(\rho)\,\varepsilon_k)`
        (``linear`` = ζ, ``quadratic`` = ρ, both ``>= 0`` and not both zero; ``step_weights`` σ as in
        :meth:`add_quadratic`, but ``> 0``: leave a step out with ``steps``).
        """
        nm = self._name(name, "soft")
        ex = self._expr(expr, steps, f"soft bound {nm!r}")
        self._check_bounds(lower, upper, ex.m, f"soft bound {nm!r}")
        lin = _nonneg_vector(linear, ex.m, f"linear penalty of soft bound {nm!r}")
        quad = _nonneg_vector(quadratic, ex.m, f"quadratic penalty of soft bound {nm!r}")
        if np.any((lin == 0) & (quad == 0)):
            raise ConfigurationError(f"soft bound {nm!r}: each row needs a linear or quadratic penalty > 0, "
                                     f"got linear={lin.tolist()} quadratic={quad.tolist()}")
        sw = _step_weights(step_weights, ex.steps, self.N, f"step_weights of soft bound {nm!r}")
        if sw is not None and np.any(sw == 0):
            raise ConfigurationError(f"step_weights of soft bound {nm!r} must be > 0 (a zero leaves the slack of "
                                     f"that step free; leave the step out with steps=), got {sw.tolist()}")
        t = Term("soft", nm, ex, lower=lower, upper=upper, linear=lin, quadratic=quad, step_weights=sw)
        self.terms.append(t)
        return t

    # ------------------------------------------------------------------ introspection
    def _dim(self, on: str) -> int:
        dims = {"x": self.nx, "u": self.nu, "y": self.ny}
        if on not in dims:
            raise ConfigurationError(f"'on' must be one of 'x', 'u', 'y', got {on!r}")
        return dims[on]

    @property
    def parameter_names(self) -> set[str]:
        """Names of all :class:`Param` used by the problem (besides the reserved runtime ones)."""
        out: set[str] = set()
        specs = [self.input_lower, self.input_upper, self.rate_lower, self.rate_upper]
        for t in self.terms:
            specs += [t.expr.const, t.lower, t.upper]
        for s in specs:
            if isinstance(s, Param):
                out.add(s.name)
        return out

    @property
    def needs_u_prev(self) -> bool:
        """Whether the OCP needs the previous input ``u_prev`` (a rate cost, rate bounds or the velocity form)."""
        return self.R is not None or self.rate_lower is not None or self.form == "velocity"

    def runtime(self, params: Mapping[str, Any]) -> dict[str, np.ndarray]:
        """Return validated reserved runtime values: ``x0``, ``u_prev``, ``D`` (N, nd), ``x_prev``, ``d_prev``."""
        N, nx, nu, nd = self.N, self.nx, self.nu, self.nd
        if params is None or "x0" not in params:
            raise ConfigurationError("params must contain 'x0' (the measured state, shape (nx,))")
        out = {"x0": _vec_param(params["x0"], nx, "x0")}
        if self.needs_u_prev:
            if "u_prev" not in params:
                raise ConfigurationError("params must contain 'u_prev' (the last applied input) for a rate "
                                         "penalty, rate bounds or the velocity form")
            out["u_prev"] = _vec_param(params["u_prev"], nu, "u_prev")
        else:
            out["u_prev"] = _vec_param(params.get("u_prev", np.zeros(nu)), nu, "u_prev")
        if nd:
            if "d" not in params:
                raise ConfigurationError(f"params must contain 'd' (measured disturbances, shape ({N}, {nd}))")
            D = np.asarray(params["d"], dtype=float)
            if D.shape == (nd,) or (D.ndim == 0 and nd == 1):
                D = np.broadcast_to(D.reshape(nd), (N, nd))
            elif D.ndim == 1 and nd == 1 and D.shape[0] in (N, N + 1):
                D = D[:N].reshape(N, 1)
            elif D.ndim == 2 and D.shape[1] == nd and D.shape[0] in (N, N + 1):
                D = D[:N]
            else:
                raise DimensionError(f"params['d'] must have shape ({N}, {nd}) or ({nd},), got {D.shape}")
            out["D"] = D
        else:
            out["D"] = np.zeros((N, 0))
        if self.form == "velocity":
            if "x_prev" not in params:
                raise ConfigurationError("the velocity form needs params['x_prev'] (the previous measured state)")
            out["x_prev"] = _vec_param(params["x_prev"], nx, "x_prev")
            out["d_prev"] = (_vec_param(params.get("d_prev", out["D"][0]), nd, "d_prev") if nd else np.zeros(0))
        return out

    def resolve(self, params: Mapping[str, Any]) -> dict[str, Any]:
        """Return all step-indexed values as arrays.

        Per term ``const``/``lower``/``upper`` of shape ``(len(steps), m)``, input and rate bounds
        ``(N, nu)``.  Raises on missing parameters and on infeasible bounds.
        """
        N = self.N
        out: dict[str, Any] = {"terms": {}}
        lo = resolve_value(self.input_lower, self.nu, N, params, "input lower bound")[:N]
        hi = resolve_value(self.input_upper, self.nu, N, params, "input upper bound")[:N]
        _check_order(lo, hi, "input bounds")
        out["u_lower"], out["u_upper"] = lo, hi
        if self.rate_lower is not None:
            lo = resolve_value(self.rate_lower, self.nu, N, params, "rate lower bound")[:N]
            hi = resolve_value(self.rate_upper, self.nu, N, params, "rate upper bound")[:N]
            _check_order(lo, hi, "rate bounds")
            out["du_lower"], out["du_upper"] = lo, hi
        for t in self.terms:
            st = t.expr.steps
            d = {"const": resolve_value(t.expr.const, t.expr.m, N, params, f"const of {t.name!r}")[st]}
            if t.kind in ("bound", "soft"):
                d["lower"] = resolve_value(t.lower, t.expr.m, N, params, f"lower of {t.name!r}")[st]
                d["upper"] = resolve_value(t.upper, t.expr.m, N, params, f"upper of {t.name!r}")[st]
                _check_order(d["lower"], d["upper"], f"bounds of {t.name!r}")
            out["terms"][t.name] = d
        return out

    # ------------------------------------------------------------------ numeric evaluation
    def stage_values(self, X: np.ndarray, U: np.ndarray, D: np.ndarray) -> np.ndarray:
        """Return the stage maps ``x_{k+1} = f^{m_k}(x_k, u_k, d_k)`` from the rows of ``X``, shape ``(N, nx)``.

        The model is applied ``m_k`` times, input and disturbance held; ``X`` is ``(N, nx)``.
        """
        def step(Xa, Ua, Da):
            return np.asarray(self.model.jacobians(Xa, Ua, Da if self.nd else None)[0])
        return compose_stages(step, np.asarray(X, dtype=float), np.asarray(U, dtype=float),
                              np.asarray(D, dtype=float), self.stage_steps)

    def outputs(self, X: np.ndarray, U: np.ndarray, D: np.ndarray) -> np.ndarray:
        """``Y[k] = h(X[k], U[min(k, N-1)], D[min(k, N-1)])`` for ``k = 0..N``; shape ``(N+1, ny)``."""
        N = self.N
        idx = np.minimum(np.arange(N + 1), N - 1)
        if self.ny == 0:
            return np.zeros((N + 1, 0))
        return np.asarray(self.model.output_jacobians(X, U[idx], D[idx])[0])

    def expression_values(self, t: Term, X, U, Y, values) -> np.ndarray:
        """Values ``G z_k + g_k`` of a term's expression at its steps, shape ``(len(steps), m)``."""
        st = t.expr.steps
        Uk = U[np.minimum(st, self.N - 1)]
        return (X[st] @ t.expr.Gx.T + Uk @ t.expr.Gu.T + Y[st] @ t.expr.Gy.T + values["terms"][t.name]["const"])

    def evaluate(self, X: np.ndarray, U: np.ndarray, params: Mapping[str, Any]) -> dict[str, float]:
        """Evaluate a candidate ``(X, U)`` on the nonlinear problem.

        Returns ``cost`` (with the minimal slacks and epigraph values), ``max_violation`` of the hard
        constraints (input, rate, affine bounds) and ``dynamics_residual`` (max abs of the model equations,
        positional or velocity form).
        """
        N = self.N
        X = np.asarray(X, dtype=float).reshape(N + 1, self.nx)
        U = np.asarray(U, dtype=float).reshape(N, self.nu)
        rt = self.runtime(params)
        values = self.resolve(params)
        Y = self.outputs(X, U, rt["D"])
        cost, viol = 0.0, 0.0

        def sigma(t: Term) -> Any:          # the term's factor per step (1 without step weights)
            return 1.0 if t.step_weights is None else t.step_weights

        for t in self.terms:
            e = self.expression_values(t, X, U, Y, values)
            if t.kind == "quadratic":
                if t.step_weights is None:
                    cost += float(np.einsum("ki,ij,kj->", e, t.array("weight"), e))
                else:
                    cost += float(np.einsum("ki,kij,kj->", e, t.step_weight(), e))
            elif t.kind == "linear":
                cost += float(e.sum())
            elif t.kind == "l1":
                cost += float(((np.abs(e) @ t.weight) * sigma(t)).sum())
            else:
                v = values["terms"][t.name]
                over = np.maximum(0.0, np.maximum(v["lower"] - e, e - v["upper"]))
                if t.kind == "soft":
                    cost += float(((over @ t.linear) * sigma(t)).sum() + ((over ** 2 @ t.quadratic) * sigma(t)).sum())
                else:
                    viol = max(viol, float(over.max(initial=0.0)))
        dU = np.diff(np.vstack([rt["u_prev"], U]), axis=0)
        if self.R is not None:
            cost += float(np.einsum("ki,ij,kj->", dU, self.R, dU))
        viol = max(viol, float(np.max(values["u_lower"] - U, initial=0.0)),
                   float(np.max(U - values["u_upper"], initial=0.0)))
        if "du_lower" in values:
            viol = max(viol, float(np.max(values["du_lower"] - dU, initial=0.0)),
                       float(np.max(dU - values["du_upper"], initial=0.0)))
        F = self.stage_values(X[:-1], U, rt["D"])
        if self.form == "velocity":
            dprev = rt["d_prev"]
            b = rt["x0"] - np.asarray(self.model.jacobians(rt["x_prev"][None], rt["u_prev"][None],
                                                           dprev[None] if self.nd else None)[0])[0]
            F = F + b
        res = max(float(np.abs(X[0] - rt["x0"]).max()), float(np.abs(X[1:] - F).max()))
        return {"cost": cost, "max_violation": viol, "dynamics_residual": res}


def _stage_steps(spec: Any, N: int, form: str) -> np.ndarray:
    """Return validated model steps per stage, ``(N,)`` ints >= 1 (all ones when ``spec`` is None)."""
    if spec is None:
        return np.ones(N, dtype=int)
    a = np.asarray(spec)
    if a.ndim != 1 or a.shape[0] != N:
        raise DimensionError(f"stage_steps must be a sequence of N = {N} positive integers, got shape {a.shape}")
    if a.dtype.kind not in "iu" and not (a.dtype.kind == "f" and np.all(a == np.round(a))):
        raise ConfigurationError(f"stage_steps must be integers (model steps per stage), got {a.tolist()}")
    a = a.astype(int)
    if np.any(a < 1):
        raise ConfigurationError(f"stage_steps must all be >= 1, got {a.tolist()}")
    if form == "velocity" and np.any(a != 1):
        raise ConfigurationError("stage_steps with stages longer than one model step need form='positional' "
                                 f"(the velocity-form QP rows assume equal stages), got {a.tolist()}")
    return a


def compose_stages(step, X: np.ndarray, U: np.ndarray, D: np.ndarray, stage_steps: np.ndarray) -> np.ndarray:
    """Return the end states of the stages, shape ``(N, nx)``.

    ``step`` (batched ``f(X, U, D) -> X+``) is applied ``stage_steps[k]`` times from ``X[k]`` with
    ``U[k]``, ``D[k]`` held.
    """
    m = np.asarray(stage_steps)
    out = np.array(step(X, U, D), dtype=float)
    for r in range(1, int(m.max(initial=1))):
        act = np.flatnonzero(m > r)
        out[act] = np.asarray(step(out[act], U[act], D[act]), dtype=float)
    return out


def _vec_param(v: Any, n: int, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise DimensionError(f"params[{name!r}] must have shape ({n},), got {np.shape(v)}")
    if not np.all(np.isfinite(a)):
        raise ConfigurationError(f"params[{name!r}] must be finite, got {a.tolist()}")
    return a


def _check_order(lo: np.ndarray, hi: np.ndarray, what: str) -> None:
    bad = np.argwhere(lo > hi)
    if bad.size:
        k, i = bad[0]
        raise ConfigurationError(f"{what}: infeasible at step {k}, row {i}: lower {lo[k, i]} > upper {hi[k, i]}")
