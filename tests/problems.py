"""Shared small problems with known answers (used by the OCP, transcription, NMPC and backend tests).

* :func:`box_qp` - a QP with a known primal and dual solution (OSQP sign convention).
* :func:`double_integrator` - an LTI double-integrator MPC as an :class:`~lmpc.ocp.OCP`, and
  :func:`double_integrator_unconstrained_solution`, its known answer without active constraints
  (a linear KKT solve written independently of the transcription).
* :func:`tanh_network_model` - a tiny tanh network as a :class:`~lmpc.models.CasadiModel` together with
  a NumPy implementation of the same map (for finite-difference and cross checks).
* :func:`solve_reference` - a high-accuracy solve of a QuadraticProgram (Clarabel through the backend
  registry).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from lmpc.models import CasadiModel, LinearModel
from lmpc.ocp import OCP, Affine, Param
from lmpc.qp.problem import QuadraticProgram
from lmpc.signals import SignalSpec

INF = np.inf


# ----------------------------------------------------------------------------------------------- QPs
def box_qp():
    r"""``min 1/2 z'Pz + q'z`` s.t. ``-1 <= z <= 1`` and a free row, ``P = diag(1, 2, 4)``.

    Unconstrained minimizer ``-q/p = (2, -0.5, -3)``: ``z* = (1, -0.5, -1)``; multipliers of the box rows
    ``y* = -(P z* + q) = (1, 0, -8)`` (upper active positive, lower active negative), 0 on the free row;
    objective ``-1.25 + 5 / 4 ... `` computed exactly below.

    Returns ``(qp, z_star, y_star, objective_star)``.
    """
    p = np.array([1.0, 2.0, 4.0])
    q = np.array([-2.0, 1.0, 12.0])
    A = sp.vstack([sp.eye(3), sp.csr_matrix(np.array([[1.0, 1.0, 1.0]]))]).tocsc()
    l = np.array([-1.0, -1.0, -1.0, -INF])
    u = np.array([1.0, 1.0, 1.0, INF])
    qp = QuadraticProgram(sp.diags(p, format="csc"), q, A, l, u)
    z = np.array([1.0, -0.5, -1.0])
    y = np.concatenate([-(p * z + q), [0.0]])
    obj = float(0.5 * p @ z ** 2 + q @ z)
    return qp, z, y, obj


def solve_reference(qp: QuadraticProgram, solver: str = "clarabel", **options):
    """A high-accuracy solution of ``qp`` (a :class:`~lmpc.qp.problem.QPSolution`)."""
    from lmpc.qp.backends import make_solver

    s = make_solver(solver, tol="high", warm_start=False, **options)
    s.setup(qp)
    sol = s.solve()
    if not sol.ok:
        raise RuntimeError(f"reference solve failed: {sol.status}")
    return sol


# ----------------------------------------------------------------------------------------------- OCPs
def double_integrator_model(dt: float = 0.1) -> LinearModel:
    """``x = (position, velocity)``, ``u = acceleration``: ``x+ = [[1, dt], [0, 1]] x + [dt^2/2, dt] u``."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt ** 2], [dt]])
    return LinearModel(A, B, state_specs=(SignalSpec("pos", "m", 1.0), SignalSpec("vel", "m/s", 1.0)),
                       input_specs=(SignalSpec("acc", "m/s2", 1.0),))


def double_integrator(N: int = 10, *, form: str = "positional", umax: float = INF, rate: float = 0.0,
                      dt: float = 0.1) -> tuple[OCP, dict]:
    r"""Regulate a double integrator to a position reference.

    .. math::

        \min \sum_{k=1}^{N} (x_k - r)^\top Q (x_k - r) + \sum_{k=0}^{N-1} \rho u_k^2 + \Delta u^\top R \Delta u
        \quad\text{s.t.}\quad |u_k| \le u_{max}

    with ``Q = diag(1, 0.1)``, ``rho = 0.01``, ``r = (Param "ref")``.  Returns ``(ocp, params)``.
    """
    model = double_integrator_model(dt)
    ocp = OCP(model, N, dt, form=form, name="double_integrator")
    ocp.add_tracking("x", [1.0, 0.1], reference=Param("ref"), name="track")
    ocp.add_tracking("u", 0.01, name="effort")
    if rate:
        ocp.set_rate_penalty(rate)
    if np.isfinite(umax):
        ocp.set_input_bounds(-umax, umax)
    params = {"x0": np.array([0.0, 0.0]), "ref": np.array([1.0, 0.0]), "u_prev": np.zeros(1),
              "x_prev": np.zeros(2)}
    return ocp, params


def double_integrator_unconstrained_solution(N: int = 10, dt: float = 0.1, x0=(0.0, 0.0), ref=(1.0, 0.0)):
    """The known answer of :func:`double_integrator` without bounds and rate penalty: (X, U).

    Condensed by hand: ``X_{1..N} = Phi x0 + Gamma U``; the normal equations of the least-squares cost are
    solved directly (independent of lmpc's transcription)."""
    A = np.array([[1.0, dt], [0.0, 1.0]])
    B = np.array([[0.5 * dt ** 2], [dt]])
    x0, ref = np.asarray(x0, float), np.asarray(ref, float)
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(1, N + 1)])
    Gam = np.zeros((2 * N, N))
    for k in range(1, N + 1):
        for j in range(k):
            Gam[2 * (k - 1):2 * k, j] = (np.linalg.matrix_power(A, k - 1 - j) @ B).ravel()
    Qb = np.kron(np.eye(N), np.diag([1.0, 0.1]))
    r = np.tile(ref, N)
    H = Gam.T @ Qb @ Gam + 0.01 * np.eye(N)
    g = Gam.T @ Qb @ (Phi @ x0 - r)
    U = -np.linalg.solve(H, g)
    X = np.vstack([x0, (Phi @ x0 + Gam @ U).reshape(N, 2)])
    return X, U.reshape(N, 1)


# ----------------------------------------------------------------------------------------------- tanh network
def tanh_network_weights(nx: int = 2, nu: int = 1, nd: int = 1, hidden: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    n_in = nx + nu + nd
    W1 = rng.normal(scale=0.6, size=(hidden, n_in))
    b1 = rng.normal(scale=0.2, size=hidden)
    W2 = rng.normal(scale=0.3, size=(nx, hidden))
    b2 = rng.normal(scale=0.05, size=nx)
    return W1, b1, W2, b2


def tanh_network_numpy(weights, nx: int = 2):
    """``f(x, u, d) = 0.7 x + W2 tanh(W1 [x; u; d] + b1) + b2`` and ``h(x, u, d) = [x0 * x1 + u0, tanh(x1)]``."""
    W1, b1, W2, b2 = weights

    def f(x, u, d=None):
        z = np.concatenate([x, u, np.zeros(0) if d is None else d])
        return 0.7 * x + W2 @ np.tanh(W1 @ z + b1) + b2

    def h(x, u, d=None):
        return np.array([x[0] * x[1] + u[0], np.tanh(x[1])])

    return f, h


def tanh_network_model(hidden: int = 4, seed: int = 0) -> CasadiModel:
    """The tiny tanh network of :func:`tanh_network_numpy` (nx=2, nu=1, nd=1, ny=2) as a CasadiModel."""
    import casadi as ca

    W1, b1, W2, b2 = tanh_network_weights(hidden=hidden, seed=seed)
    x, u, d = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 1)
    z = ca.vertcat(x, u, d)
    f = 0.7 * x + ca.mtimes(ca.DM(W2), ca.tanh(ca.mtimes(ca.DM(W1), z) + ca.DM(b1))) + ca.DM(b2)
    h = ca.vertcat(x[0] * x[1] + u[0], ca.tanh(x[1]))
    return CasadiModel(x, u, f, d=d, h=h, name="tiny_tanh")


def tanh_network_ocp(N: int = 6, form: str = "positional") -> tuple[OCP, dict]:
    """A small nonlinear OCP on the tanh network: output tracking, an l1 term, a soft bound, bounds, rate."""
    model = tanh_network_model()
    ocp = OCP(model, N, 0.1, form=form, name="tiny_tanh")
    ocp.add_tracking("y", [1.0, 0.5], reference=Param("yref"), name="track_y")
    ocp.add_l1(Affine(u=[1.0], const=Param("uref", -1.0)), weight=0.1, name="l1_u")
    ocp.add_soft_bound(Affine(x=[0.0, 1.0]), upper=0.3, linear=5.0, quadratic=10.0, name="soft_x1")
    ocp.set_input_bounds(-1.0, 1.0)
    ocp.set_rate_penalty(0.05)
    params = {"x0": np.array([0.1, -0.2]), "x_prev": np.array([0.1, -0.2]), "u_prev": np.zeros(1),
              "d": np.linspace(0.0, 0.5, N), "d_prev": 0.0, "yref": np.array([0.2, 0.1]), "uref": 0.3}
    return ocp, params
