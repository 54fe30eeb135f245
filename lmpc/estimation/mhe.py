r"""Moving-horizon estimation as an :class:`~lmpc.ocp.OCP`, solved as a QP by any backend of the QP core.

Window of the last :math:`M` samples :math:`t_{k-M+1}..t_k`.  In the scaled estimation state
:math:`\xi` (:mod:`lmpc.estimation.model`), with whitened noise :math:`v`:

.. math::

    \min_{\xi, v}\ \|v_0\|^2 + \sum_{j=1}^{M} \|v_j\|^2
        + \sum_{j=1}^{M} \big\|\Sigma_j^{-1}\big(y_j - c(\xi_j)\big)\big\|^2_{\text{masked}}

    \text{s.t.}\quad \xi_0 = \bar\xi,\quad \xi_1 = \bar\xi + \bar L v_0\ \text{(arrival)},\quad
    \xi_{j+1} = F(\xi_j, h_j, u_j, d_j) + Q^{1/2} v_j\ \ (j = 1..M).

The OCP (horizon :math:`N = M+1`, positional form) has the state :math:`\xi`, the input :math:`v` and the
measured disturbance :math:`[h_j, u_j, N_{e,j}, w_{inj,j}, \phi_j, \sigma^{-1}_j, \mathrm{vec}\,\bar L]`
-- :math:`\phi_0 = 1` switches stage 0 to the arrival step, :math:`\sigma^{-1}` whitens the readings
(0 for a masked channel: a rejected sample or a dropped sensor contributes nothing).  The outputs are
:math:`y = \sigma^{-1}\odot c(\xi)`, tracked with weight :math:`I` to the reference
:math:`\sigma^{-1}\odot y_{meas}` at steps :math:`1..M`; the inputs are tracked to 0 with weight
:math:`I`.  Stage :math:`M \to M+1` only predicts (its :math:`v_M = 0`).  The estimate is :math:`\xi_M`.

**Arrival cost from the EKF.**  An :class:`~lmpc.estimation.ekf.ExtendedKalmanFilter` runs beside the
MHE; :math:`\bar L = \mathrm{chol}(P)` is the EKF's posterior covariance at the window start and
:math:`\bar\xi` the MHE's own previous estimate of that instant (the smoothed :math:`\xi_2` of the
previous window).  Until the window is full the estimate is the EKF's.

**Linearization** (``linearization="ekf"``, default): each stage is expanded once, when it enters the
window, at the EKF's estimate of that instant, with the Jacobian the EKF computed there (the real-time
iteration choice: one model Jacobian per sample, shared with the EKF; the QP matrices of the older
stages are reused).  ``linearization="previous"`` re-linearizes every stage along the previous MHE
solution (shifted) at every step (a full Gauss-Newton step, ``M`` Jacobians per sample).
``variant="ipopt"`` solves the same OCP with IPOPT (:class:`lmpc.nmpc.NMPC`): the nonlinear reference.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError
from .ekf import ExtendedKalmanFilter

__all__ = ["MovingHorizonEstimator"]

_STATUS_OK = ("optimal", "inaccurate", "solved", "max_iter_reached")


class MovingHorizonEstimator:
    """The MHE of the module docstring.

    Parameters
    ----------
    M : int
        Window length in samples (default 10 = 0.2 s).
    solver : str
        QP backend name (:func:`lmpc.qp.backends.make_solver`; default ``"osqp"``) or ``"ipopt"``.
    linearization : {"ekf", "previous"}
        Expansion trajectory (module docstring).
    ekf : ExtendedKalmanFilter, optional
        The EKF of the arrival cost (default: a new one with ``ekf_options``).
    solver_options : mapping
        Passed to the backend (default ``{"tol": "high"}`` where supported).
    """

    name = "mhe"

    def __init__(self, M: int = 10, *, solver: str = "osqp", linearization: str = "ekf",
                 ekf: ExtendedKalmanFilter | None = None, solver_options: Mapping[str, Any] | None = None,
                 ipopt_options: Mapping[str, Any] | None = None, condensed: bool = False,
                 **ekf_options: Any) -> None:
        if not (isinstance(M, int) and M >= 2):
            raise ConfigurationError(f"MHE window M: expected an integer >= 2, got {M!r}")
        if linearization not in ("ekf", "previous"):
            raise ConfigurationError(f"MHE linearization: expected 'ekf' or 'previous', got {linearization!r}")
        self.M, self.solver_name, self.linearization = M, str(solver), linearization
        self.ekf = ekf if ekf is not None else ExtendedKalmanFilter(**ekf_options)
        self.model_est = self.ekf.model
        self.ocp, self.model = self._build_ocp()
        self._yref = np.zeros((M + 2, self.model_est.ny))
        self._d_zero = np.zeros((M + 1, self._nd))
        self.variant = "ipopt" if self.solver_name == "ipopt" else "qp"
        if self.variant == "qp":
            from ..qp.backends import make_solver
            from ..qp.condensed import CondensedTranscription
            from ..qp.transcription import SparseTranscription

            self.condensed = bool(condensed)
            self.tr = (CondensedTranscription if condensed else SparseTranscription)(self.ocp, scaling=False)
            opts = dict(solver_options or {})
            self.solver = make_solver(self.solver_name, **opts)
            self._setup = False
        else:
            from ..nmpc import NMPC

            opts = {"tol": 1e-8, "max_iter": 100, "warm_start": True}
            opts.update(dict(ipopt_options or {}))
            self.nmpc = NMPC(self.ocp, **opts)
        self._ready = False
        self.last_timing: dict[str, float] = {}
        self.last_status = "not_solved"
        self.last_iterations = 0

    # ------------------------------------------------------------------ the OCP description
    def _build_ocp(self):
        import casadi as ca

        from ..models import CasadiModel
        from ..ocp import OCP, Param

        me = self.model_est
        ne, nh, ny = me.ne, me.nh, me.ny
        self._nd = nd = nh + 5 + ny + ne * ne
        xi, v, d = ca.SX.sym("xi", ne), ca.SX.sym("v", ne), ca.SX.sym("d", nd)
        h, ucmd, dd = d[:nh], d[nh:nh + 2], d[nh + 2:nh + 4]
        flag, isig = d[nh + 4], d[nh + 5:nh + 5 + ny]
        L = ca.reshape(d[nh + 5 + ny:], ne, ne)
        pred = me.symbolic["predict"]
        meas = me.symbolic["measure"]
        xn, _, _ = pred(xi, h, ucmd, dd)
        sq = ca.DM(np.sqrt(self.ekf.q))
        f = (1 - flag) * (xn + sq * v) + flag * (xi + ca.mtimes(L, v))
        y, _ = meas(xi, dd)
        model = CasadiModel(xi, v, f, d, isig * y, name="mhe")
        N = self.M + 1
        ocp = OCP(model, N, self.model_est.dt, form="positional", name="mhe")
        ocp.add_tracking("u", np.eye(ne), reference=0.0, steps="stage", name="noise")
        ocp.add_tracking("y", np.eye(ny), reference=Param("y_ref"), steps=list(range(1, self.M + 1)),
                         name="measurements")
        self._sq = np.sqrt(self.ekf.q)
        return ocp, model

    def config(self) -> dict[str, Any]:
        """Return the estimator's settings (window ``M``, QP solver, linearization, the EKF's) as JSON-ready data."""
        return {"estimator": self.name, "M": self.M, "solver": self.solver_name,
                "linearization": self.linearization, "ekf": self.ekf.config()}

    # ------------------------------------------------------------------ state
    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the measured channels, in reading order (the inner EKF's)."""
        return self.ekf.channels

    @property
    def y_pred(self) -> np.ndarray:
        """The readings predicted by the last time update (channel order, physical units)."""
        return self.ekf.y_pred

    @property
    def x8(self) -> np.ndarray:
        """The estimated engine states (physical units)."""
        return self.xi[:8] * self.model_est.nominal[:8]

    @property
    def delta(self) -> np.ndarray:
        """The estimated integrating disturbances (state units per second)."""
        return self.xi[8:] * self.model_est.nominal[8:]

    def reset(self, x0: np.ndarray, u0: Sequence[float], P0: np.ndarray | None = None) -> None:
        """Restart at the state ``x0`` with the last command ``u0`` (covariance ``P0``; default: the EKF's); empty the window."""
        self.ekf.reset(x0, u0, P0)
        self.xi = self.ekf.xi.copy()
        M = self.M
        # per sample of the window: (xi_ekf, P_ekf, F, A, y_meas, isig, d-row)
        self._win: deque = deque(maxlen=M + 1)
        self._prev_X: np.ndarray | None = None
        self._prev_U: np.ndarray | None = None
        self._arrival: np.ndarray | None = None
        self._pending: dict[str, Any] | None = None
        self._h_prev = self.ekf.h.copy()
        self._xi_prev = self.ekf.xi.copy()
        self._ready = True
        self.k = 0
        if self.variant == "ipopt":
            self.nmpc.reset()

    def predict(self, u: Sequence[float], d: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """Return the EKF's time update (its prediction serves the innovation test); remembers the stage data."""
        h_before, xi_before = self.ekf.h.copy(), self.ekf.xi.copy()
        t0 = time.perf_counter()
        out = self.ekf.predict(u, d)
        self._pending = {"xi0": xi_before, "h0": h_before, "u": np.asarray(u, float).copy(),
                         "d": np.asarray(d, float).copy(), "F": self.ekf.xi_pred.copy()}
        self.last_timing = {"predict": time.perf_counter() - t0}
        return out

    def innovation(self, y: np.ndarray) -> np.ndarray:
        """Return the normalized innovations of the readings ``y`` at the last prediction (the EKF's)."""
        return self.ekf.innovation(y)

    def r(self) -> np.ndarray:
        """Return the measurement variances at the predicted readings (the EKF's)."""
        return self.ekf.r()

    def correct(self, y: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """EKF update, then the MHE over the window ending with the readings ``y``; returns :attr:`x8`."""
        t0 = time.perf_counter()
        me, ekf = self.model_est, self.ekf
        ny = me.ny
        y = np.asarray(y, dtype=float)
        mk = np.ones(ny) if mask is None else np.asarray(mask, dtype=float)
        mk = np.where(np.isfinite(y), mk, 0.0)
        r_now = ekf.r()
        ekf.correct(y, mk)
        pend = self._pending
        if pend is None:
            raise ConfigurationError("MHE.correct called before predict()")
        # the stage that ended now: from the previous posterior (xi0, h0) under (u, d) to the current sample
        A = ekf.A
        isig = mk / np.sqrt(r_now)
        # the window entry of the current sample (its transition to the next sample is filled in later)
        if self._win:
            last = self._win[-1]
            last["F"], last["A"], last["u"], last["d"], last["h"] = pend["F"], A, pend["u"], pend["d"], pend["h0"]
        Yc, Cc = self._measure(ekf.xi, pend["d"], isig)
        self._win.append({"xi": ekf.xi.copy(), "P": ekf.P.copy(), "y": np.where(mk > 0, y, 0.0), "isig": isig,
                          "F": None, "A": None, "u": None, "d": None, "h": ekf.h.copy(), "Y": Yc, "Cx": Cc})
        self.k += 1
        t1 = time.perf_counter()
        self.last_timing["ekf"] = t1 - t0
        if len(self._win) < self.M:
            self.xi = ekf.xi.copy()
            self.last_status, self.last_iterations = "filling", 0
            self.last_timing["solve"] = 0.0
            return self.x8
        if len(self._win) > self.M:
            self._win.popleft()
        status, iters, xi = self._solve()
        self.last_status, self.last_iterations = status, iters
        if xi is not None and np.all(np.isfinite(xi)):
            self.xi = xi
            np.clip(self.xi[:8], ekf._lo_s, ekf._hi_s, out=self.xi[:8])
        else:
            self.xi = ekf.xi.copy()
            self.last_status = f"{status}:ekf"
        self.last_timing["mhe"] = time.perf_counter() - t1
        return self.x8

    def step(self, y, u, d, mask=None) -> np.ndarray:
        """Run one sample: time update with ``u``, ``d``, then measurement update with ``y`` (``mask``); return :attr:`x8`."""
        self.predict(u, d)
        return self.correct(y, mask)

    # ------------------------------------------------------------------ internals
    def _d_rows(self, win) -> tuple[np.ndarray, np.ndarray]:
        me = self.model_est
        ne, nh, ny = me.ne, me.nh, me.ny
        N = self.M + 1
        D = np.zeros((N, self._nd))
        P0 = win[0]["P"]
        try:
            L = np.linalg.cholesky(0.5 * (P0 + P0.T) + 1e-12 * np.eye(ne))
        except np.linalg.LinAlgError:
            L = np.diag(np.sqrt(np.maximum(np.diag(P0), 1e-12)))
        D[0, nh + 4] = 1.0
        D[0, nh + 5 + ny:] = L.T.reshape(-1)           # column-major vec for casadi reshape
        D[0, nh + 2:nh + 4] = win[0]["d"] if win[0]["d"] is not None else 0.0
        for j in range(1, N):
            e = win[j - 1]
            if e["h"] is not None:
                D[j, :nh] = e["h"]
            if e["u"] is not None:
                D[j, nh:nh + 2] = e["u"]
                D[j, nh + 2:nh + 4] = e["d"]
            else:
                D[j, nh:nh + 4] = D[j - 1, nh:nh + 4]
            D[j, nh + 5:nh + 5 + ny] = e["isig"]
        # stage 0's dd (the flow outputs are not costed at 0) and the speed/fuel of the last stage
        return D, L

    def _solve(self):
        me = self.model_est
        ne = me.ne
        M, N = self.M, self.M + 1
        win = list(self._win)
        arrival = self._arrival if self._arrival is not None else win[0]["xi"]
        Yref = self._yref
        for j in range(1, M + 1):
            np.multiply(win[j - 1]["isig"], win[j - 1]["y"], out=Yref[j])
        if self.variant == "ipopt":
            D, L = self._d_rows(win)
            params = {"x0": arrival, "d": D, "y_ref": Yref}
            guess = None
            if self._prev_X is not None:
                guess = (np.vstack([self._prev_X[1:], self._prev_X[-1:]]), np.zeros((N, ne)))
            try:
                sol = self.nmpc.solve(params, guess=guess if self.nmpc._prev is None else None)
            except Exception as e:  # noqa: BLE001 - IPOPT failures become a status, the EKF carries on
                return f"exception:{type(e).__name__}", 0, None
            if sol.x is None:
                return str(sol.status), int(sol.iterations), None
            X = sol.x
            status, iters = str(getattr(sol.status, "value", sol.status)), int(sol.iterations)
        else:
            # the positional QP does not read d (the affine terms carry it): a constant zero array
            P0 = win[0]["P"]
            try:
                L = np.linalg.cholesky(P0 + 1e-12 * np.eye(ne))
            except np.linalg.LinAlgError:
                L = np.diag(np.sqrt(np.maximum(np.diag(P0), 1e-12)))
            D = self._d_zero
            params = {"x0": arrival, "d": D, "y_ref": Yref}
            lin = self._ltv(win, arrival, D, L)
            qp = self.tr.update(lin, params)
            if not self._setup:
                self.solver.setup(qp)
                self._setup = True
            else:
                try:
                    self.solver.update(qp)
                except ConfigurationError:          # a changed pattern: rebuild the workspace
                    self.solver.setup(qp)
            qs = self.solver.solve()
            if qs.x is None:
                return str(qs.status), int(getattr(qs, "iterations", 0)), None
            sol = self.tr.solution(qs)
            X = sol.x
            status, iters = str(getattr(sol.status, "value", sol.status)), int(sol.iterations)
        self._prev_X = X
        self._arrival = X[2].copy()
        return status, iters, X[M].copy()

    def _ltv(self, win, arrival, D, L):
        from ..linearize import LTVTrajectory

        me = self.model_est
        ne, ny, nd = me.ne, me.ny, self._nd
        M, N = self.M, self.M + 1
        bufs = self.__dict__.get("_ltv_bufs")
        if bufs is None:
            sq = np.diag(self._sq)
            B = np.broadcast_to(sq, (N, ne, ne)).copy()
            bufs = self._ltv_bufs = {
                "X": np.empty((N + 1, ne)), "F": np.empty((N, ne)), "A": np.empty((N, ne, ne)), "B": B,
                "c": np.empty((N, ne)), "Y": np.zeros((N + 1, ny)), "Cx": np.zeros((N + 1, ny, ne)),
                "U": np.zeros((N, ne)), "E": np.zeros((N, ne, nd)), "Cu": np.zeros((N + 1, ny, ne)),
                "Cd": np.zeros((N + 1, ny, nd))}
        X, F, A, B, Y, Cx = bufs["X"], bufs["F"], bufs["A"], bufs["B"], bufs["Y"], bufs["Cx"]
        X[0] = arrival
        F[0] = arrival
        A[0] = np.eye(ne)
        B[0] = L
        lin_prev = self.linearization == "previous" and self._prev_X is not None
        for j in range(1, N):
            e = win[j - 1]
            xbar = self._prev_X[j + 1] if (lin_prev and j < M) else e["xi"]
            X[j] = xbar
            if j < M:
                if lin_prev:
                    F[j], A[j] = self._eval_predict(xbar, e["h"], e["u"], e["d"])
                else:
                    F[j], A[j] = e["F"], e["A"]
            else:                       # the prediction stage after the last sample
                F[j] = xbar
                A[j] = np.eye(ne)
            if j <= M:
                if lin_prev and j < M:
                    Y[j], Cx[j] = self._measure(X[j], e["d"] if e["d"] is not None else win[j - 2]["d"], e["isig"])
                else:
                    Y[j], Cx[j] = e["Y"], e["Cx"]
        X[N] = F[N - 1]
        c = bufs["c"]
        np.subtract(F, np.einsum("kij,kj->ki", A, X[:N]), out=c)
        return LTVTrajectory(X=X, U=bufs["U"], D=D, F=F, A=A, B=B, E=bufs["E"], c=c, Y=Y, Cx=Cx,
                             Cu=bufs["Cu"], Cd=bufs["Cd"])

    def _measure(self, xi, d, isig):
        """Whitened predicted readings and their Jacobian at ``xi``."""
        mb = getattr(self, "_meas_buf", None)
        if mb is None:
            mb = self._meas_buf = self.model_est.buffered("measure")
        mb.ins[0][:] = xi
        mb.ins[1][:] = d
        mb.call()
        return isig * mb.outs[0], isig[:, None] * mb.outs[1].T

    def _eval_predict(self, xi, h, u, d):
        b = getattr(self, "_jac_buf", None)
        if b is None:
            b = self._jac_buf = self.model_est.buffered("predict")
        b.ins[0][:] = xi
        b.ins[1][:] = h
        b.ins[2][:] = u
        b.ins[3][:] = d
        b.call()
        return b.outs[0].copy(), b.outs[2].T.copy()
