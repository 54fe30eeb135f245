r"""Sparse multiple-shooting transcription of a linearized :class:`~lmpc.ocp.OCP` into a QP in OSQP form.

Given the LTV data of :mod:`lmpc.linearize`, the OCP becomes the QP

.. math::

    \min_z \tfrac12 z^\top P z + q^\top z \quad\text{s.t.}\quad l \le A z \le u,
    \qquad z = (x_0,\dots,x_N,\ u_0,\dots,u_{N-1},\ \varepsilon,\ t),

with rows (each a named block of the :class:`~lmpc.qp.layout.QPLayout`)

* ``x0``: :math:`x_0 = \hat x_0`;
* ``dynamics``: positional :math:`x_{k+1} - A_k x_k - B_k u_k = c_k`, or velocity
  :math:`x_{k+1} - (I+A_k)x_k + A_k x_{k-1} - B_k u_k + B_k u_{k-1} = E_k(d_k - d_{k-1})` (with the
  measured :math:`x_{-1}, u_{-1}, d_{-1}` moved to the right-hand side at ``k = 0``);
* ``u_bounds`` :math:`\underline u_k \le u_k \le \overline u_k`; ``du_bounds``
  :math:`\underline{\Delta u}_k \le u_k - u_{k-1} \le \overline{\Delta u}_k`;
* ``bound:<name>`` :math:`\underline g - g_k \le G_k z_k \le \overline g - g_k`;
* ``soft_lo:<name>`` :math:`G_k z_k + \varepsilon_k \ge \underline s - g_k`, ``soft_hi:<name>``
  :math:`G_k z_k - \varepsilon_k \le \overline s - g_k`, ``slack:<name>`` :math:`\varepsilon_k \ge 0`;
* ``l1_pos:<name>`` :math:`G_k z_k - t_k \le -g_k`, ``l1_neg:<name>`` :math:`G_k z_k + t_k \ge -g_k`
  (LP epigraph of :math:`w^\top|G_k z_k + g_k|`, cost :math:`w^\top t_k`);
* optional trust region ``tr_u``, ``tr_x``: :math:`|u_k - \bar u_k| \le \Delta_u`,
  :math:`|x_k - \bar x_k| \le \Delta_x` (``k \ge 1``).

Outputs enter through their linearization :math:`y_k \approx Y_k + C^x_k(x_k - \bar x_k) + C^u_k(u_k -
\bar u_k)`, so :math:`G_k` and :math:`g_k` of expressions in ``y`` change every step.

**Fixed pattern.**  The sparsity patterns of ``P`` and ``A`` are built once from the structure (model
Jacobian sparsity when the model provides ``jacobian_sparsity()``, dense blocks otherwise), explicit zeros
kept.  :meth:`SparseTranscription.update` writes only ``P.data``, ``A.data``, ``q``, ``l``, ``u`` in place:
every value is written into a preallocated triplet buffer through precomputed views and summed into
``.data`` with one ``np.bincount`` per matrix (no sparse-matrix construction).

**Scaling.**  With ``scaling=True`` the QP is in normalized units :math:`z = D_z\tilde z` (signal nominal
values of the model specs; slacks and epigraph variables by the nominal size of their expression) and rows
are scaled by :math:`D_r`: the QP solved is :math:`\tilde P = c\,D_z P D_z`, :math:`\tilde q = c\,D_z q`,
:math:`\tilde A = D_r A D_z`, :math:`\tilde l = D_r l`, :math:`\tilde u = D_r u` (``c = cost_scale``).
:meth:`SparseTranscription.solution` undoes it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..errors import ConfigurationError, DimensionError
from ..linearize import LTVTrajectory, as_index
from ..ocp import OCP, OCPSolution, Param
from .layout import QPLayout
from .problem import QuadraticProgram, SolveStatus

__all__ = ["SparseTranscription", "model_sparsity", "stage_sparsity"]

INF = np.inf


def model_sparsity(model) -> dict[str, np.ndarray]:
    """Boolean structural masks ``A, B, E, Cx, Cu, Cd`` of the model Jacobians (dense when unknown)."""
    nx, nu, nd, ny = model.nx, model.nu, model.nd, model.ny
    dense = {"A": np.ones((nx, nx), bool), "B": np.ones((nx, nu), bool), "E": np.ones((nx, nd), bool),
             "Cx": np.ones((ny, nx), bool), "Cu": np.ones((ny, nu), bool), "Cd": np.ones((ny, nd), bool)}
    fn = getattr(model, "jacobian_sparsity", None)
    if fn is None:
        return dense
    given = fn()
    for k, v in given.items():
        v = np.asarray(v, dtype=bool)
        if k in dense and v.shape == dense[k].shape:
            dense[k] = v
    return dense


def stage_sparsity(mask: dict[str, np.ndarray], m_max: int) -> dict[str, np.ndarray]:
    """Return the structural masks of the Jacobians of the model applied up to ``m_max`` times.

    The input and the disturbance are held (:class:`~lmpc.ocp.OCP` ``stage_steps``): ``A^j`` and ``sum_{i<j} A^i B`` (``E`` alike)
    for ``j <= m_max``, united; the output masks are unchanged.
    """
    A = mask["A"].astype(np.int64)
    P, Aall = A.copy(), mask["A"].copy()
    SB, SE = mask["B"].copy(), mask["E"].copy()
    for _ in range(1, m_max):
        SB |= (P @ mask["B"].astype(np.int64)) > 0
        SE |= (P @ mask["E"].astype(np.int64)) > 0
        P = ((A @ P) > 0).astype(np.int64)
        Aall |= P > 0
    return {**mask, "A": Aall, "B": SB, "E": SE}


class _Triplets:
    """(row, col) entries with a value buffer; built once into a CSC pattern with a position map."""

    def __init__(self, shape: tuple[int, int]) -> None:
        self.shape = shape
        self._r: list[np.ndarray] = []
        self._c: list[np.ndarray] = []
        self._v: list[np.ndarray] = []
        self.n = 0

    def add(self, r, c, values=None) -> slice:
        r, c, v = np.broadcast_arrays(np.asarray(r, dtype=np.int64), np.asarray(c, dtype=np.int64),
                                      np.asarray(0.0 if values is None else values, dtype=float))
        r, c, v = r.ravel(), c.ravel(), v.ravel().copy()
        self._r.append(r)
        self._c.append(c)
        self._v.append(v)
        sl = slice(self.n, self.n + r.size)
        self.n += r.size
        return sl

    def build(self, upper: bool = False):
        m, n = self.shape
        r = np.concatenate(self._r) if self._r else np.zeros(0, np.int64)
        c = np.concatenate(self._c) if self._c else np.zeros(0, np.int64)
        vals = np.concatenate(self._v) if self._v else np.zeros(0)
        if upper and np.any(r > c):
            raise RuntimeError("internal error: an entry below the diagonal of P")  # pragma: no cover
        key = c * m + r
        ukeys, pos = np.unique(key, return_inverse=True)
        rows = (ukeys % m).astype(np.int32)
        cols = ukeys // m
        indptr = np.searchsorted(cols, np.arange(n + 1)).astype(np.int32)
        M = sp.csc_matrix((np.zeros(ukeys.size), rows, indptr), shape=(m, n))
        return M, pos.astype(np.intp), vals, rows, cols


class SparseTranscription:
    r"""The sparse QP of an :class:`~lmpc.ocp.OCP` with a fixed pattern (formulation in the module docstring).

    Parameters
    ----------
    ocp : OCP
    scaling : bool
        Work in normalized units (signal nominal values); recommended for first-order solvers.
    cost_scale : float
        Positive factor on the objective of the QP that is solved.
    trust_region : dict, optional
        ``{"u": radius, "x": radius}`` (scalars or per-component vectors; either key optional): adds the
        rows :math:`|u_k - \bar u_k| \le \Delta_u`, :math:`|x_k - \bar x_k| \le \Delta_x`.  The radii
        can be changed later through :attr:`trust_radius`.

    Attributes
    ----------
    qp : QuadraticProgram
        The QP (its ``P.data``, ``A.data``, ``q``, ``l``, ``u`` are rewritten in place by :meth:`update`).
    layout : QPLayout
    """

    def __init__(self, ocp: OCP, *, scaling: bool = True, cost_scale: float = 1.0,
                 trust_region: Mapping[str, Any] | None = None) -> None:
        if not isinstance(ocp, OCP):
            raise ConfigurationError(f"ocp must be an OCP, got {type(ocp).__name__}")
        if not (np.isfinite(cost_scale) and cost_scale > 0):
            raise ConfigurationError(f"cost_scale must be finite and > 0, got {cost_scale!r}")
        self.ocp = ocp
        self.scaling = bool(scaling)
        self.cost_scale = float(cost_scale)
        N, nx, nu, nd, ny = ocp.N, ocp.nx, ocp.nu, ocp.nd, ocp.ny
        self.N, self.nx, self.nu, self.nd, self.ny = N, nx, nu, nd, ny
        self.sparsity = model_sparsity(ocp.model)
        m_max = int(np.max(getattr(ocp, "stage_steps", np.ones(1, int))))
        if m_max > 1:      # stages of several model steps: the composite Jacobians fill in
            self.sparsity = stage_sparsity(self.sparsity, m_max)
        tr = dict(trust_region or {})
        unknown = set(tr) - {"u", "x"}
        if unknown:
            raise ConfigurationError(f"trust_region keys must be 'u' and/or 'x', got {sorted(unknown)}")
        self.trust_radius: dict[str, np.ndarray] = {}
        for key, n in (("u", nu), ("x", nx)):
            if key in tr:
                r = np.asarray(tr[key], dtype=float)
                r = np.full(n, float(r)) if r.ndim == 0 else r.reshape(-1)
                if r.shape != (n,) or np.any(~(r > 0)):
                    raise ConfigurationError(f"trust_region[{key!r}] must be > 0 with shape ({n},), got {tr[key]!r}")
                self.trust_radius[key] = r
        self.uses_y = any(t.expr.uses_y for t in ocp.terms)
        self._read_plan = None
        self._build()

    # ================================================================== structure
    def _build(self) -> None:
        ocp = self.ocp
        N, nx, nu = self.N, self.nx, self.nu
        L = QPLayout()
        bx = L.add_variables("x", (N + 1, nx))
        bu = L.add_variables("u", (N, nu))
        self._ox, self._ou = bx.start, bu.start
        for t in ocp.terms:
            if t.kind == "soft":
                L.add_variables(f"slack:{t.name}", (t.expr.steps.size, t.expr.m))
            elif t.kind == "l1":
                L.add_variables(f"epi:{t.name}", (t.expr.steps.size, t.expr.m))
        # rows are added while the A triplets are collected
        self.layout = L
        self._rowblocks: dict[str, Any] = {}
        self._dyn: list[tuple[str, Any]] = []       # dynamic A-value writers
        At = _Triplets((0, 0))       # the shape is set once all rows are known
        rowscale: list[np.ndarray] = []

        Xc = bx.indices()           # (N+1, nx)
        Uc = bu.indices()           # (N, nu)
        xnom = np.array([s.nominal for s in ocp.model.state_specs])
        unom = np.array([s.nominal for s in ocp.model.input_specs])
        ynom = np.array([s.nominal for s in ocp.model.output_specs]) if self.ny else np.zeros(0)
        colscale = np.ones(L.n)
        colscale[bx.slice] = np.tile(xnom, N + 1)
        colscale[bu.slice] = np.tile(unom, N)

        # -- x0 rows
        b = L.add_rows("x0", (nx,))
        At.add(b.indices(), Xc[0], 1.0)
        rowscale.append(1.0 / xnom)

        # -- dynamics rows (N, nx); row (k, i)
        b = L.add_rows("dynamics", (N, nx))
        R = b.indices()                                   # (N, nx)
        rowscale.append(np.tile(1.0 / xnom, N))
        At.add(R, Xc[1:], 1.0)                            # +I on x_{k+1}
        Amask, Bmask = self.sparsity["A"], self.sparsity["B"]
        ai, aj = np.nonzero(Amask)
        bi, bj = np.nonzero(Bmask)
        self._A_ij, self._B_ij = (ai, aj), (bi, bj)
        kk = np.arange(N)[:, None]
        if ocp.form == "positional":
            self._slA = At.add(R[kk, ai[None]], Xc[:N][kk, aj[None]])        # -A_k on x_k
            self._slB = At.add(R[kk, bi[None]], Uc[kk, bj[None]])            # -B_k on u_k
        else:
            # -(I + A_k) on x_k: pattern = A mask plus the diagonal
            mI = Amask | np.eye(nx, dtype=bool)
            ii, ij = np.nonzero(mI)
            self._IA_ij = (ii, ij)
            self._IA_diag = (ii == ij).astype(float)
            self._slIA = At.add(R[kk, ii[None]], Xc[:N][kk, ij[None]])
            self._slB = At.add(R[kk, bi[None]], Uc[kk, bj[None]])
            if N > 1:
                k1 = np.arange(1, N)[:, None]
                self._slAm = At.add(R[k1, ai[None]], Xc[k1 - 1, aj[None]])  # +A_k on x_{k-1}
                self._slBm = At.add(R[k1, bi[None]], Uc[k1 - 1, bj[None]])  # +B_k on u_{k-1}

        # -- input bounds
        b = L.add_rows("u_bounds", (N, nu))
        At.add(b.indices(), Uc, 1.0)
        rowscale.append(np.tile(1.0 / unom, N))
        if ocp.rate_lower is not None:
            b = L.add_rows("du_bounds", (N, nu))
            Rr = b.indices()
            At.add(Rr, Uc, 1.0)
            if N > 1:
                At.add(Rr[1:], Uc[:-1], -1.0)
            rowscale.append(np.tile(1.0 / unom, N))

        # -- expression rows
        self._exprs: list[dict[str, Any]] = []
        Cxm, Cum = self.sparsity["Cx"], self.sparsity["Cu"]
        for t in ocp.terms:
            ex = t.expr
            S = ex.steps
            Su = np.minimum(S, N - 1)
            ns, m = S.size, ex.m
            dyn = ex.uses_y
            G = np.hstack([ex.Gx, ex.Gu])                                     # (m, nx+nu)
            mask = G != 0
            if dyn:
                Gyb = ex.Gy != 0
                mask = mask | np.hstack([(Gyb.astype(int) @ Cxm.astype(int)) > 0,
                                         (Gyb.astype(int) @ Cum.astype(int)) > 0])
            cols_step = np.concatenate([Xc[S], Uc[Su]], axis=1)               # (ns, nx+nu)
            mi, mj = np.nonzero(mask)
            # expression nominal size (for scaling of its rows and of its slack/epigraph variables)
            vnom = np.concatenate([xnom, unom])
            enom = np.abs(G) @ vnom + (np.abs(ex.Gy) @ ynom if self.ny else 0.0)
            enom = np.where(enom > 0, enom, 1.0)
            info: dict[str, Any] = dict(term=t, S=S, Su=Su, mask=mask, mi=mi, mj=mj, dyn=dyn, G=G,
                                        cols=cols_step, enom=enom, slots=[])
            self._exprs.append(info)
            if t.kind in ("quadratic", "linear"):
                continue
            Gvals = np.broadcast_to(G[mi, mj], (ns, mi.size))

            def add_expr_rows(name, extra_col=None, extra_val=0.0, ns=ns, m=m, mi=mi, mj=mj, cols_step=cols_step,
                              Gvals=Gvals, info=info, enom=enom):
                blk = L.add_rows(name, (ns, m))
                Rb = blk.indices()                                            # (ns, m)
                sl = At.add(Rb[:, mi], cols_step[:, mj], Gvals)
                info["slots"].append(sl)
                if extra_col is not None:
                    At.add(Rb, extra_col, extra_val)
                rowscale.append(np.tile(1.0 / enom, ns))
                return blk

            if t.kind == "bound":
                info["rows"] = {"bound": add_expr_rows(f"bound:{t.name}")}
            elif t.kind == "soft":
                sc = L.variables[f"slack:{t.name}"]
                colscale[sc.slice] = np.tile(enom, ns)
                Sc = sc.indices()
                rows = {}
                if isinstance(t.lower, Param) or np.any(np.isfinite(np.asarray(t.lower, dtype=float))):
                    rows["lo"] = add_expr_rows(f"soft_lo:{t.name}", Sc, 1.0)
                if isinstance(t.upper, Param) or np.any(np.isfinite(np.asarray(t.upper, dtype=float))):
                    rows["hi"] = add_expr_rows(f"soft_hi:{t.name}", Sc, -1.0)
                blk = L.add_rows(f"slack:{t.name}", (ns, m))
                At.add(blk.indices(), Sc, 1.0)
                rowscale.append(np.tile(1.0 / enom, ns))
                rows["nonneg"] = blk
                info["rows"] = rows
            elif t.kind == "l1":
                ec = L.variables[f"epi:{t.name}"]
                colscale[ec.slice] = np.tile(enom, ns)
                Ec = ec.indices()
                info["rows"] = {"pos": add_expr_rows(f"l1_pos:{t.name}", Ec, -1.0),
                                "neg": add_expr_rows(f"l1_neg:{t.name}", Ec, 1.0)}

        # -- trust region
        if "u" in self.trust_radius:
            b = L.add_rows("tr_u", (N, nu))
            At.add(b.indices(), Uc, 1.0)
            rowscale.append(np.tile(1.0 / unom, N))
        if "x" in self.trust_radius:
            b = L.add_rows("tr_x", (N, nx))
            At.add(b.indices(), Xc[1:], 1.0)
            rowscale.append(np.tile(1.0 / xnom, N))

        n, m = L.n, L.m
        At.shape = (m, n)
        A, self._Apos, self._Avals, arows, acols = At.build()
        self._Annz = A.nnz

        # ------------------------------------------------------------ P and q
        Pt = _Triplets((n, n))
        qt = _Triplets((n, 1))
        nv = nx + nu
        self._quad: list[dict[str, Any]] = []
        H_static = np.zeros((N + 1, nv, nv))
        Hmask = np.zeros((N + 1, nv, nv), bool)
        for info in self._exprs:
            t = info["term"]
            S = info["S"]
            G = info["G"]
            if t.kind == "quadratic":
                W = t.array("weight")
                if info["dyn"]:
                    Mm = info["mask"].astype(float)
                    Hm = (Mm.T @ (np.abs(W) + np.eye(W.shape[0])) @ Mm) > 0
                    Hmask[S] |= Hm
                else:
                    H = 2.0 * G.T @ t.step_weight(expand=False) @ G          # (nv, nv) or (ns, nv, nv)
                    H_static[S] += H
                    Hmask[S] |= H != 0
                colmask = info["mask"].any(axis=0)
                qj = np.nonzero(colmask)[0]
                info["q_cols"] = qj
                info["q_slot"] = qt.add(info["cols"][:, qj], 0)
            elif t.kind == "linear":
                colmask = info["mask"].any(axis=0)
                qj = np.nonzero(colmask)[0]
                info["q_cols"] = qj
                info["q_slot"] = qt.add(info["cols"][:, qj], 0, np.broadcast_to(G.sum(axis=0)[qj], (S.size, qj.size)))
            elif t.kind == "l1":
                eci = L.variables[f"epi:{t.name}"].indices()
                qt.add(eci, 0, t.step_weight())
            elif t.kind == "soft":
                sci = L.variables[f"slack:{t.name}"].indices()
                qt.add(sci, 0, t.step_weight("linear"))
                quad = t.step_weight("quadratic")
                if np.any(quad > 0):
                    Pt.add(sci, sci, 2.0 * quad)
        # per-step Hessian blocks over (x_k, u_min(k, N-1)), upper triangle in global order
        Xc_all = Xc
        Ucol = Uc[np.minimum(np.arange(N + 1), N - 1)]
        cols_all = np.concatenate([Xc_all, Ucol], axis=1)            # (N+1, nv)
        self._Hsteps = np.nonzero(Hmask.reshape(N + 1, -1).any(axis=1))[0]
        self._Hmask = Hmask
        hs = self._Hsteps
        if hs.size:
            ua = np.triu(np.ones((nv, nv), bool))
            hm = Hmask[hs].any(axis=0) & ua          # one mask for all steps (kept simple)
            hi, hj = np.nonzero(hm)
            self._H_ij = (hi, hj)
            ci = cols_all[hs][:, hi]
            cj = cols_all[hs][:, hj]
            r_, c_ = np.minimum(ci, cj), np.maximum(ci, cj)
            self._slH = Pt.add(r_, c_, H_static[hs][:, hi, hj])
            self._H_static = H_static[hs]
            self._H_dynamic = any(info["dyn"] and info["term"].kind == "quadratic" for info in self._exprs)
        else:
            self._H_dynamic = False
        # rate penalty
        if ocp.R is not None:
            Rm = 2.0 * ocp.R
            nzi, nzj = np.nonzero(np.triu(Rm != 0))
            diag_count = np.full(N, 2.0)
            diag_count[-1] = 1.0
            Pt.add(Uc[:, nzi], Uc[:, nzj], diag_count[:, None] * Rm[nzi, nzj][None])
            if N > 1:
                fi, fj = np.nonzero(Rm != 0)
                Pt.add(Uc[:-1, fi], Uc[1:, fj], -Rm[fi, fj][None])
            self._q_rate = qt.add(Uc[0], 0)
        # make sure every variable has a diagonal entry position (explicit zero) for solvers that like it
        Pt.add(np.arange(n), np.arange(n), 0.0)
        P, self._Ppos, self._Pvals, prows, pcols = Pt.build(upper=True)
        qt.shape = (n, 1)
        self._qpos = np.concatenate(qt._r) if qt._r else np.zeros(0, np.intp)
        self._qvals = np.concatenate(qt._v) if qt._v else np.zeros(0)

        # ------------------------------------------------------------ scaling factors
        Dr = np.concatenate([np.atleast_1d(r).ravel() for r in rowscale])
        if Dr.shape != (m,):  # pragma: no cover - internal consistency
            raise RuntimeError(f"internal error: row scale has {Dr.size} entries for {m} rows")
        if not self.scaling:
            Dr = np.ones(m)
            colscale = np.ones(n)
        self.Dz, self.Dr = colscale, Dr
        self._sA = Dr[arows] * colscale[acols]
        self._sP = self.cost_scale * colscale[prows] * colscale[pcols]
        self._sq = self.cost_scale * colscale
        self._lphys = np.zeros(m)
        self._uphys = np.zeros(m)
        self.qp = QuadraticProgram(P, np.zeros(n), A, np.zeros(m), np.zeros(m), layout=L)
        # QuadraticProgram may have copied the matrices; write through the stored objects from now on
        self._views()
        self._write_static_bounds()

    def _views(self) -> None:
        L = self.layout
        self._l = {name: self._lphys[b.slice].reshape(b.shape) for name, b in L.rows.items()}
        self._u = {name: self._uphys[b.slice].reshape(b.shape) for name, b in L.rows.items()}

    def _write_static_bounds(self) -> None:
        ocp = self.ocp
        for info in self._exprs:
            t = info["term"]
            if t.kind == "soft":
                self._l[f"slack:{t.name}"][...] = 0.0
                self._u[f"slack:{t.name}"][...] = INF
                if "lo" in info["rows"]:
                    self._u[f"soft_lo:{t.name}"][...] = INF
                if "hi" in info["rows"]:
                    self._l[f"soft_hi:{t.name}"][...] = -INF
            elif t.kind == "l1":
                self._l[f"l1_pos:{t.name}"][...] = -INF
                self._u[f"l1_neg:{t.name}"][...] = INF
        # constant values resolved once
        N = self.N
        self._const_cache: dict[int, np.ndarray] = {}
        self._const_specs: list[Any] = []
        for info in self._exprs:
            t = info["term"]
            info["const"] = self._spec(t.expr.const, t.expr.m, info["S"], f"const of {t.name!r}")
            if t.kind in ("bound", "soft"):
                info["lower"] = self._spec(t.lower, t.expr.m, info["S"], f"lower of {t.name!r}")
                info["upper"] = self._spec(t.upper, t.expr.m, info["S"], f"upper of {t.name!r}")
        steps = np.arange(N)
        self._ulo = self._spec(ocp.input_lower, self.nu, steps, "input lower bound")
        self._uhi = self._spec(ocp.input_upper, self.nu, steps, "input upper bound")
        if ocp.rate_lower is not None:
            self._dulo = self._spec(ocp.rate_lower, self.nu, steps, "rate lower bound")
            self._duhi = self._spec(ocp.rate_upper, self.nu, steps, "rate upper bound")

    def _spec(self, spec: Any, m: int, steps: np.ndarray, what: str):
        """Return a constant resolved now, or a (Param, row index for (N, m) values, row index for (N+1, m)) tuple."""
        from ..ocp import resolve_value

        if isinstance(spec, Param):
            rows_n = np.minimum(steps, self.N - 1)
            # the last entry: a buffer for a scalar or (m,) value broadcast over the steps
            return (spec, as_index(rows_n), as_index(steps), what, m, np.empty((steps.size, m)))
        return resolve_value(spec, m, self.N, None, what)[steps]

    def _value(self, s, params: Mapping[str, Any]) -> np.ndarray:
        """Return the value of a resolved spec at its steps, shape ``(len(steps), m)`` (fast path for Params).

        May return a (read-only) view of the parameter value; callers never write into it.
        """
        if type(s) is not tuple:
            return s
        spec, rows_n, rows_n1, what, m, buf = s
        try:
            v = params[spec.name]
        except (KeyError, TypeError):
            raise ConfigurationError(f"parameter {spec.name!r} (used by {what}) has no value; pass it in params") from None
        if type(v) is not np.ndarray or v.dtype != np.float64:
            v = np.asarray(v, dtype=float)
        N = self.N
        shp = v.shape
        if shp == (N, m):
            out = v[rows_n]
        elif shp == (N + 1, m):
            out = v[rows_n1]
        elif m == 1 and shp == (N,):
            out = v[rows_n].reshape(-1, 1)
        elif m == 1 and shp == (N + 1,):
            out = v[rows_n1].reshape(-1, 1)
        elif shp == (m,) or v.ndim == 0:
            buf[...] = v
            out = buf
        else:
            raise DimensionError(f"parameter {spec.name!r} ({what}) must be a scalar or have shape ({m},), "
                                 f"({N}, {m}) or ({N + 1}, {m}); got {shp}")
        return out * spec.scale if spec.scale != 1.0 else out

    def _prepare_fast(self) -> None:
        """Return views into the value buffers and row vectors used by :meth:`update` (no allocation there)."""
        N, nx = self.N, self.nx
        Av = self._Avals
        self._A_full = bool(self.sparsity["A"].all())
        self._B_full = bool(self.sparsity["B"].all())
        if self.ocp.form == "positional":
            self._vA = Av[self._slA].reshape(N, -1)
        else:
            self._vIA = Av[self._slIA].reshape(N, -1)
            self._negI = -np.eye(nx)
            if N > 1:
                self._vAm = Av[self._slAm].reshape(N - 1, -1)
                self._vBm = Av[self._slBm].reshape(N - 1, -1)
        self._vB = Av[self._slB].reshape(N, -1)
        nu = self.nu
        if self._B_full:
            self._vB3 = self._vB.reshape(N, nx, nu)
        if self._A_full:
            if self.ocp.form == "positional":
                self._vA3 = self._vA.reshape(N, nx, nx)
            else:
                self._vIA3 = self._vIA.reshape(N, nx, nx)
                if N > 1:
                    self._vAm3 = self._vAm.reshape(N - 1, nx, nx)
        for a in ("_vA3", "_vB3", "_vIA3", "_vAm3"):   # views, never copies
            if hasattr(self, a) and not np.shares_memory(getattr(self, a), Av):  # pragma: no cover
                raise RuntimeError(f"internal error: {a} is not a view of the value buffer")
        self._l_x0, self._u_x0 = self._l["x0"], self._u["x0"]
        self._l_dyn, self._u_dyn = self._l["dynamics"], self._u["dynamics"]
        self._l_ub, self._u_ub = self._l["u_bounds"], self._u["u_bounds"]
        self._u_param = isinstance(self._ulo, tuple) or isinstance(self._uhi, tuple)
        if self.nd:
            self._dbuf = np.zeros((N + 1, self.nd))
        self._R2neg = None if self.ocp.R is None else -2.0 * self.ocp.R
        self._uidx = np.minimum(np.arange(N + 1), N - 1)
        self._mats_written = False
        self._Cu_zero = not self.sparsity["Cu"].any()     # outputs independent of u: no Cu products
        # flat positions of the structural Jacobian entries (np.take into the value views is cheaper
        # than two-array fancy indexing)
        self._A_flat = (self._A_ij[0] * nx + self._A_ij[1]).astype(np.intp)
        self._B_flat = (self._B_ij[0] * nu + self._B_ij[1]).astype(np.intp)
        if self.ocp.form != "positional":
            self._IA_flat = (self._IA_ij[0] * nx + self._IA_ij[1]).astype(np.intp)
        qv = self._qvals
        for info in self._exprs:
            t = info["term"]
            nm = t.name
            info["views"] = {}
            if t.kind == "quadratic":
                qj = info["q_cols"]
                info["q_view"] = qv[info["q_slot"]].reshape(info["S"].size, qj.size)
                info["WG"] = np.matmul(2.0 * t.step_weight(expand=False), info["G"][:, qj])   # (m, nq) or (ns, m, nq)
            elif t.kind == "linear" and info["dyn"]:
                info["q_view"] = qv[info["q_slot"]].reshape(info["S"].size, info["q_cols"].size)
            elif t.kind == "bound":
                info["views"] = {"l": self._l[f"bound:{nm}"], "u": self._u[f"bound:{nm}"]}
            elif t.kind == "soft":
                if "lo" in info["rows"]:
                    info["views"]["lo"] = self._l[f"soft_lo:{nm}"]
                if "hi" in info["rows"]:
                    info["views"]["hi"] = self._u[f"soft_hi:{nm}"]
            elif t.kind == "l1":
                info["views"] = {"pos": self._u[f"l1_pos:{nm}"], "neg": self._l[f"l1_neg:{nm}"]}
            info["slot_views"] = [Av[sl] for sl in info["slots"]]
        self._writers = [self._make_writer(info) for info in self._exprs]
        if self._H_dynamic:
            hi_, hj_ = self._H_ij
            nv = self.nx + self.nu
            self._H_flat = (hi_ * nv + hj_).astype(np.intp)
            self._vH = self._Pvals[self._slH].reshape(self._Hsteps.size, hi_.size)
            dq = [info for info in self._exprs if info["dyn"] and info["term"].kind == "quadratic"]
            self._H_direct = len(dq) == 1 and np.array_equal(dq[0]["S"], self._Hsteps)
            # one dynamic quadratic term on a part of the Hessian steps: H = H_static, plus G'WG on the
            # term's steps, in one reused buffer
            self._H_one = not self._H_direct and len(dq) == 1 and bool(np.isin(dq[0]["S"], self._Hsteps).all())
            if self._H_one:
                self._H_pos = as_index(np.searchsorted(self._Hsteps, dq[0]["S"]))
                self._H_buf = np.empty_like(self._H_static)
                self._H_buf2 = self._H_buf.reshape(self._H_buf.shape[0], -1)
        else:
            self._H_direct = self._H_one = False

    def _make_writer(self, info):
        """Return a closure writing the rows / linear cost / Hessian block of one term (no per-step dispatch)."""
        t = info["term"]
        kind, nm = t.kind, t.name
        views = info["views"]
        const = info["const"]
        value = self._value
        dyn = info["dyn"]
        S = info["S"]
        Sx = as_index(S)
        if dyn:
            ex = t.expr
            Gx, Gu, Gy, GyT = ex.Gx, ex.Gu, ex.Gy, np.ascontiguousarray(ex.Gy.T)
            mi, mj = info["mi"], info["mj"]
            slot_views = info["slot_views"]
            sel = (mi * (self.nx + self.nu) + mj).astype(np.intp)

            nxv = self.nx
            if self._Cu_zero:
                # outputs that do not depend on u: the u-columns of G are the constant Gu, written once
                # into a reused buffer (G is consumed within the same update)
                Gbuf = np.empty((S.size, ex.m, self.nx + self.nu))
                Gbuf[:, :, nxv:] = Gu
                Gbuf_x = Gbuf[:, :, :nxv]

                def full_g(lin):
                    np.add(np.matmul(Gy, lin.Cx[Sx]), Gx, out=Gbuf_x)
                    return Gbuf
            else:
                def full_g(lin):
                    return np.concatenate([Gx + np.matmul(Gy, lin.Cx[Sx]), Gu + np.matmul(Gy, lin.Cu[Sx])], axis=2)

            def g_matrix(lin):
                """Jacobian of the term's expression in (x, u); writes its constraint-row values."""
                Gfull = full_g(lin)
                if slot_views:
                    vals = np.take(Gfull.reshape(Gfull.shape[0], -1), sel, axis=1)
                    for v in slot_views:
                        v[...] = vals.reshape(v.shape)
                return Gfull

            def g_vector(params, lin, yoff, mats):
                if mats:
                    g_matrix(lin)
                return value(const, params) + yoff[Sx] @ GyT
        else:
            def g_vector(params, lin, yoff, mats):
                return value(const, params)

        if kind == "quadratic":
            q_view = info["q_view"]
            if dyn:
                W2 = 2.0 * t.step_weight(expand=False)                                  # (m, m) or (ns, m, m)
                qj = info["q_cols"]
                full_q = qj.size == self.nx + self.nu and np.array_equal(qj, np.arange(qj.size))

                WG = None           # 2 W G of the last Jacobians (kept while they are unchanged)

                def write(params, lin, yoff, check, hk, mats):
                    nonlocal WG
                    if mats:
                        Gfull = g_matrix(lin)
                        WG = np.matmul(W2, Gfull)                                # (ns, m, nv)
                        Hk = np.matmul(Gfull.transpose(0, 2, 1), WG)             # (ns, nv, nv)
                        hk.append(Hk if self._H_direct or self._H_one else (S, Hk))
                    g = g_vector(params, lin, yoff, False)
                    qk = np.matmul(g[:, None, :], WG)[:, 0]
                    q_view[...] = qk if full_q else qk[:, qj]
            else:
                WG = info["WG"]
                if WG.ndim == 2:
                    def write(params, lin, yoff, check, hk, mats):
                        np.matmul(value(const, params), WG, out=q_view)
                else:       # per-step weights: one (1, m) @ (m, nq) product per step
                    def write(params, lin, yoff, check, hk, mats):
                        np.matmul(value(const, params)[:, None, :], WG, out=q_view[:, None, :])
        elif kind == "linear":
            if dyn:
                q_view, qj = info["q_view"], info["q_cols"]

                def write(params, lin, yoff, check, hk, mats):
                    if mats:
                        q_view[...] = g_matrix(lin).sum(axis=1)[:, qj]
            else:
                def write(params, lin, yoff, check, hk, mats):
                    return None
        elif kind == "l1":
            pos, neg = views["pos"], views["neg"]

            def write(params, lin, yoff, check, hk, mats):
                g = g_vector(params, lin, yoff, mats)
                np.negative(g, out=pos)
                neg[...] = pos
        elif kind == "soft":
            lo_v, hi_v = views.get("lo"), views.get("hi")
            lower, upper = info["lower"], info["upper"]

            def write(params, lin, yoff, check, hk, mats):
                g = g_vector(params, lin, yoff, mats)
                if lo_v is not None:
                    np.subtract(value(lower, params), g, out=lo_v)
                if hi_v is not None:
                    np.subtract(value(upper, params), g, out=hi_v)
        else:  # bound
            l_v, u_v = views["l"], views["u"]
            lower, upper = info["lower"], info["upper"]

            def write(params, lin, yoff, check, hk, mats):
                g = g_vector(params, lin, yoff, mats)
                lo = value(lower, params)
                hi = value(upper, params)
                if check and (lo > hi).any():
                    k, i = np.argwhere(lo > hi)[0]
                    raise ConfigurationError(f"bounds of {nm!r} infeasible at its step {S[k]}, row {i}: "
                                             f"{lo[k, i]} > {hi[k, i]}")
                np.subtract(lo, g, out=l_v)
                np.subtract(hi, g, out=u_v)
        return write

    # ================================================================== update
    def update(self, lin: LTVTrajectory, params: Mapping[str, Any], *, check: bool = True,
               same_jacobians: bool = False) -> QuadraticProgram:
        """Write the QP of the linearization ``lin`` and the parameter values ``params`` in place.

        ``params`` holds ``x0``, ``u_prev`` (when needed), ``d`` (when ``nd > 0``), ``x_prev``/``d_prev``
        (velocity form) and every :class:`~lmpc.ocp.Param` of the OCP.  Returns :attr:`qp` (same object).
        With ``check=True`` infeasible parameter bounds raise :class:`~lmpc.errors.ConfigurationError`.

        ``same_jacobians=True`` declares that ``lin.A``, ``lin.B``, ``lin.Cx`` and ``lin.Cu`` hold the
        values of the previous call (multi-rate linearization with frozen Jacobians): only the vectors
        ``q``, ``l``, ``u`` are rewritten and ``P.data``, ``A.data`` are left as they are (the first call
        always writes everything).  The result is the same as a full update.
        """
        if not hasattr(self, "_vB"):
            self._prepare_fast()
        ocp = self.ocp
        N, nx, nu = self.N, self.nx, self.nu
        l, u = self._l, self._u
        try:
            x0 = params["x0"]
        except (KeyError, TypeError):
            raise ConfigurationError("params must contain 'x0' (the measured state)") from None
        A_k, B_k = lin.A, lin.B
        if A_k.shape != (N, nx, nx) or B_k.shape != (N, nx, nu):
            raise DimensionError(f"linearization must have A of shape {(N, nx, nx)} and B {(N, nx, nu)}, got "
                                 f"{A_k.shape} and {B_k.shape}")
        self._l_x0[...] = x0
        self._u_x0[...] = x0
        dyn_l = self._l_dyn
        mats = not (same_jacobians and self._mats_written)
        # dense Jacobian blocks are written through (N, nx, .) views of the value buffer: no reshape
        # copies of the (strided) A_k, B_k
        if mats:
            if self._B_full:
                np.negative(B_k, out=self._vB3)
            else:
                np.take(B_k.reshape(N, -1), self._B_flat, axis=1, out=self._vB, mode="clip")
                np.negative(self._vB, out=self._vB)
            if ocp.form == "positional":
                if self._A_full:
                    np.negative(A_k, out=self._vA3)
                else:
                    np.take(A_k.reshape(N, -1), self._A_flat, axis=1, out=self._vA, mode="clip")
                    np.negative(self._vA, out=self._vA)
            else:
                if self._A_full:
                    np.subtract(self._negI, A_k, out=self._vIA3)
                    if N > 1:
                        self._vAm3[...] = A_k[1:]
                else:
                    A2 = A_k.reshape(N, -1)
                    np.take(A2, self._IA_flat, axis=1, out=self._vIA, mode="clip")
                    np.subtract(-self._IA_diag, self._vIA, out=self._vIA)
                    if N > 1:
                        np.take(A2[1:], self._A_flat, axis=1, out=self._vAm, mode="clip")
                if N > 1:
                    np.negative(self._vB[1:], out=self._vBm)
        if ocp.form == "positional":
            dyn_l[...] = lin.c
        else:
            try:
                xp, up = params["x_prev"], params["u_prev"]
            except KeyError:
                raise ConfigurationError("the velocity form needs params 'x_prev' and 'u_prev'") from None
            rhs0 = A_k[0] @ xp + B_k[0] @ up
            if self.nd:
                D = params["d"] if "d" in params else self._disturbances(params)
                if np.shape(D) != (N, self.nd):
                    D = self._disturbances(params)
                buf = self._dbuf
                buf[0] = params["d_prev"] if "d_prev" in params else D[0]
                buf[1:] = D
                np.subtract(buf[1:], buf[:-1], out=buf[:-1])
                if self.nd == 1:    # E_k (d_k - d_{k-1}) as a broadcast product (no stacked matmul)
                    np.multiply(lin.E[:, :, 0], buf[:-1], out=dyn_l)
                else:
                    np.matmul(lin.E, buf[:-1, :, None], out=dyn_l[:, :, None])
                dyn_l[0] -= rhs0
            else:
                dyn_l[0] = -rhs0
        self._u_dyn[...] = dyn_l

        # inputs
        ulo, uhi = self._value(self._ulo, params), self._value(self._uhi, params)
        self._l_ub[...] = ulo
        self._u_ub[...] = uhi
        if check and self._u_param and (ulo > uhi).any():
            k, i = np.argwhere(ulo > uhi)[0]
            raise ConfigurationError(f"input bounds infeasible at step {k}, input {i}: {ulo[k, i]} > {uhi[k, i]}")
        uprev: Any = None                   # params["u_prev"] when the OCP needs it
        if ocp.needs_u_prev:
            try:
                uprev = params["u_prev"]
            except KeyError:
                raise ConfigurationError("params must contain 'u_prev' (rate penalty, rate bounds or velocity form)") from None
        if ocp.rate_lower is not None:
            lo, hi = l["du_bounds"], u["du_bounds"]
            lo[...] = self._value(self._dulo, params)
            hi[...] = self._value(self._duhi, params)
            lo[0] += uprev
            hi[0] += uprev
        qv = self._qvals
        R2neg = self._R2neg                 # None exactly when the OCP has no rate cost
        if R2neg is not None:
            qv[self._q_rate] = R2neg @ uprev

        # expressions (one precompiled writer per term; see _make_writer)
        if self.uses_y:
            yoff = lin.Y - np.matmul(lin.Cx, lin.X[:, :, None])[:, :, 0]
            if not self._Cu_zero:
                yoff -= np.matmul(lin.Cu, lin.U[self._uidx][:, :, None])[:, :, 0]
        else:
            yoff = None
        hk: list[Any] = []                  # filled by the dynamic quadratic terms only
        for write in self._writers:
            write(params, lin, yoff, check, hk, mats)
        if self._H_dynamic and mats:
            if self._H_direct:
                # one dynamic quadratic term over exactly the Hessian steps: H = H_static + G'WG
                Hk = hk[0]
                Hk += self._H_static
                np.take(Hk.reshape(Hk.shape[0], -1), self._H_flat, axis=1, out=self._vH, mode="clip")
            elif self._H_one:
                Hb = self._H_buf
                Hb[...] = self._H_static
                Hb[self._H_pos] += hk[0]
                np.take(self._H_buf2, self._H_flat, axis=1, out=self._vH, mode="clip")
            else:
                Hdyn = np.zeros((self.N + 1,) + self._H_static.shape[1:])
                for S, Hk in hk:
                    Hdyn[S] += Hk
                Hv = self._H_static + Hdyn[self._Hsteps]
                np.take(Hv.reshape(Hv.shape[0], -1), self._H_flat, axis=1, out=self._vH, mode="clip")

        if "u" in self.trust_radius:
            r = self.trust_radius["u"]
            np.subtract(lin.U, r, out=l["tr_u"])
            np.add(lin.U, r, out=u["tr_u"])
        if "x" in self.trust_radius:
            r = self.trust_radius["x"]
            np.subtract(lin.X[1:], r, out=l["tr_x"])
            np.add(lin.X[1:], r, out=u["tr_x"])

        qp = self.qp
        if mats:
            np.multiply(np.bincount(self._Apos, weights=self._Avals, minlength=self._Annz), self._sA, out=qp.A.data)
            if self._H_dynamic or not self._mats_written:
                np.multiply(np.bincount(self._Ppos, weights=self._Pvals, minlength=qp.P.nnz), self._sP,
                            out=qp.P.data)
            self._mats_written = True
        np.multiply(np.bincount(self._qpos, weights=qv, minlength=qp.n), self._sq, out=qp.q)
        np.multiply(self._lphys, self.Dr, out=qp.l)
        np.multiply(self._uphys, self.Dr, out=qp.u)
        return qp

    def _disturbances(self, params) -> np.ndarray:
        N, nd = self.N, self.nd
        try:
            D = np.asarray(params["d"], dtype=float)
        except KeyError:
            raise ConfigurationError(f"params must contain 'd' (measured disturbances, shape ({N}, {nd}))") from None
        if D.shape == (N, nd):
            return D
        if D.shape == (nd,) or (D.ndim == 0 and nd == 1):
            return np.broadcast_to(D.reshape(nd), (N, nd))
        if D.ndim == 2 and D.shape[1] == nd and D.shape[0] == N + 1:
            return D[:N]
        if D.ndim == 1 and nd == 1 and D.shape[0] in (N, N + 1):
            return D[:N, None]
        raise DimensionError(f"params['d'] must have shape ({N}, {nd}) or ({nd},), got {D.shape}")

    # ================================================================== read back
    def unscale(self, z: np.ndarray) -> np.ndarray:
        """Physical primal vector from a solution of the (scaled) QP."""
        return np.asarray(z, dtype=float) * self.Dz

    def scale(self, z_phys: np.ndarray) -> np.ndarray:
        """Scaled primal vector (what the QP solver works with) from a physical one."""
        return np.asarray(z_phys, dtype=float) / self.Dz

    def unscale_dual(self, y: np.ndarray) -> np.ndarray:
        """Multipliers of the physical rows from those of the scaled QP."""
        return np.asarray(y, dtype=float) * self.Dr / self.cost_scale

    def solution(self, sol: Any) -> OCPSolution:
        """Return an :class:`~lmpc.ocp.OCPSolution` from a :class:`~lmpc.qp.problem.QPSolution` (or a primal vector).

        ``x``/``u`` are ``None`` unless the QP solution holds a primal point; an inaccurate solve keeps its
        status.
        """
        if isinstance(sol, np.ndarray):
            z, status, extras = sol, SolveStatus.OPTIMAL, {}
            obj, iters, t, backend = float("nan"), 0, 0.0, ""
        else:
            z, status = sol.x, sol.status
            obj, iters, t, backend = sol.objective / self.cost_scale, sol.iterations, sol.solve_time, sol.backend
            extras = {"y": None if sol.y is None else self.unscale_dual(sol.y)}
        out = OCPSolution(status=status, objective=obj, iterations=iters, solve_time=t, backend=backend, extras=extras)
        if z is None:
            return out
        zp = self.unscale(z)
        if zp.shape != (self.layout.n,):
            raise DimensionError(f"z must have shape ({self.layout.n},), got {zp.shape}")
        plan = self._read_plan
        if plan is None:
            plan = self._read_plan = self._make_read_plan()
        # views into zp, a fresh array of this call (no copies; extras["z"] is the same memory)
        (xs, xsh), (us, ush), blocks = plan
        out.x = zp[xs].reshape(xsh)
        out.u = zp[us].reshape(ush)
        for target, key, sl, shp in blocks:
            (out.slacks if target == 0 else out.epigraph)[key] = zp[sl].reshape(shp)
        out.extras["z"] = zp
        return out

    def _make_read_plan(self):
        L = self.layout
        blocks = []
        for name, b in L.variables.items():
            if name.startswith("slack:"):
                blocks.append((0, name[6:], b.slice, b.shape))
            elif name.startswith("epi:"):
                blocks.append((1, name[4:], b.slice, b.shape))
        xb, ub = L.variables["x"], L.variables["u"]
        return (xb.slice, xb.shape), (ub.slice, ub.shape), tuple(blocks)

    def primal_guess(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Return a scaled primal vector from trajectories (slacks and epigraph variables set to 0)."""
        zp = np.zeros(self.layout.n)
        zp[self.layout.variables["x"].slice] = np.asarray(X, dtype=float).ravel()
        zp[self.layout.variables["u"].slice] = np.asarray(U, dtype=float).ravel()
        return self.scale(zp)

    def fresh(self) -> SparseTranscription:
        """Return a new transcription of the same OCP (same options), e.g. to check updates against a fresh build."""
        tr = {k: v.copy() for k, v in self.trust_radius.items()} or None
        return SparseTranscription(self.ocp, scaling=self.scaling, cost_scale=self.cost_scale, trust_region=tr)
