r"""The estimation model: the controllers' discrete airpath model, disturbance states and a sensor model.

State of the estimators (scaled, :math:`\xi = z / z_{nom}`):

.. math::

    z = [x_{1..8},\ \delta_1..\delta_{n_\delta}],\qquad
    x^+_{1..8} = F_{1..8}(x, h, u, d) + T_s\, G\,\delta,\qquad \delta^+ = \delta,\qquad
    h^+ = \text{shift}(h, u)

with :math:`F` the airpath model of :func:`lmpc.control.airpath_model.build_airpath_model` (RK4 of the
plant's equations at 20 ms, ``delays="states"``) and :math:`h` its delay states -- the commands the
controller applied, known exactly, so they are carried along but not estimated (no covariance).  The
optional disturbance states :math:`\delta` are constant rates [state unit / s] added to chosen gas/turbo
states (default ``p_im``, ``p_em``): integrating disturbances that absorb a model error in the pressure
dynamics, so that the estimate -- and with the rate-based feedback MPC the tracking -- stays offset-free
under model error.

Measurement model :math:`y = c(x)`: the production sensor channels (:mod:`lmpc.estimation.sensors`) that
are functions of the state -- ``p_im_kpa``, ``p_em_kpa``, ``maf_kgph`` (:math:`W_c`),
``egr_pos_pct``/``vgt_pos_pct`` (the actuator positions) and optionally ``n_t_krpm``; the engine-out
NOx sensor is not in the filter (its 0.2 s delay and 0.7 s lag make it a slow consistency check, see
:class:`lmpc.estimation.block.EstimatorBlock`).  Sensor lags (2-15 ms) are not modelled; they are part
of the measurement noise.

Both the one-step prediction with its Jacobian (AD) and the measurement Jacobian are CasADi functions
compiled to C once (:func:`lmpc.engine.plant.compile_casadi`), called through preallocated buffers.
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import ConfigurationError

__all__ = ["EstimationModel", "build_estimation_model", "MEASUREMENT_CHANNELS", "DISTURBANCE_STATES"]

#: channel -> (engine output, factor) of the measurement model
MEASUREMENT_CHANNELS: dict[str, tuple[str, float]] = {
    "p_im_kpa": ("p_im", 1e-3), "p_em_kpa": ("p_em", 1e-3), "maf_kgph": ("W_c", 3600.0),
    "egr_pos_pct": ("u_egr_act", 1.0), "vgt_pos_pct": ("u_vgt_act", 1.0), "n_t_krpm": ("n_t", 1e-3)}
#: states a disturbance may act on, with the nominal size of the disturbance [unit / s]
DISTURBANCE_STATES: dict[str, float] = {"p_im": 2e4, "p_em": 2e4, "X_Oim": 0.05, "X_Oem": 0.05, "omega_t": 500.0}
_STATE_NOM = np.array([1.5e5, 1.5e5, 0.2, 0.1, 6000.0, 50.0, 50.0, 50.0])


class _Buf:
    """A CasADi function on preallocated arrays (``Function.buffer``)."""

    def __init__(self, fn, ins: list[np.ndarray], outs: list[np.ndarray]) -> None:
        self.ins, self.outs = ins, outs
        self.buf, self.call = fn.buffer()
        for i, a in enumerate(ins):
            self.buf.set_arg(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12
        for i, a in enumerate(outs):
            self.buf.set_res(i, memoryview(a))  # type: ignore[arg-type]  # numpy's stubs give ndarray __buffer__ only on Python >= 3.12


@dataclass
class EstimationModel:
    """Dimensions, scaling and the compiled functions of the estimation model (module docstring).

    ``ne = 8 + n_delta`` estimated states, ``nh`` delay states, ``ny`` channels.  ``nominal`` (ne,) is
    the scaling ``z = nominal * xi``.  Functions (all in scaled state units, CasADi column-major):

    * ``predict(xi, h, u, d) -> (xi+, h+, A)``;
    * ``measure(xi, d) -> (y, C)``;
    * ``ekf_predict(xi, h, P, u, d, q) -> (xi+, h+, P+, y+, C, s, A)`` with ``P+ = A P A' + diag(q)`` and
      ``s = diag(C P+ C')``;
    * ``ekf_predict_frozen(xi, h, P, u, d, q, A)`` -- the same with a given Jacobian ``A`` (values only);
    * ``ekf_update(xi, P, y, y_pred, C, mask, r) -> (xi+, P+)`` (Joseph form; channels with ``mask = 0``
      have no effect).
    """

    airpath: Any
    channels: tuple[str, ...]
    disturbances: tuple[str, ...]
    nominal: np.ndarray
    nh: int
    functions: dict[str, Any]
    compiled: bool
    symbolic: dict[str, Any]

    @property
    def ne(self) -> int:
        """Number of estimated states: the 8 engine states plus the disturbances."""
        return 8 + len(self.disturbances)

    @property
    def ny(self) -> int:
        """Number of measured channels."""
        return len(self.channels)

    @property
    def dt(self) -> float:
        """Sample time [s] of the airpath model."""
        return float(self.airpath.dt)

    def buffered(self, name: str) -> _Buf:
        """Return a new buffered evaluator of function ``name`` with zeroed arrays."""
        fn = self.functions[name]
        def arr(shape):                     # CasADi (r, c) column-major = NumPy (c, r) C-order
            r, c = shape
            return np.zeros(r) if c == 1 else np.zeros((c, r))

        return _Buf(fn, [arr(fn.size_in(i)) for i in range(fn.n_in())],
                    [arr(fn.size_out(i)) for i in range(fn.n_out())])

    def history(self, egr: float, vgt: float) -> np.ndarray:
        """Delay states for commands ``(egr, vgt)`` held in the past."""
        am = self.airpath
        return np.concatenate([np.full(am.D_egr, float(egr)), np.full(am.D_vgt, float(vgt))])

    def config(self) -> dict[str, Any]:
        """Return the model's settings (channels, disturbances, sample time, sub-steps, model hash) as JSON-ready data."""
        return {"channels": list(self.channels), "disturbances": list(self.disturbances), "dt": self.dt,
                "n_sub": self.airpath.n_sub, "compiled": self.compiled, "airpath_model_hash": self.airpath.model_hash()}


def build_estimation_model(params: Any = None, *, dt: float = 0.02, channels: Sequence[str] | None = None,
                           disturbances: Sequence[str] = (), compile: bool = True) -> EstimationModel:
    """Build (and compile, cached per process) the estimation model of the module docstring.

    ``channels`` default: all of :data:`MEASUREMENT_CHANNELS` but ``n_t_krpm``; ``disturbances`` a subset of
    :data:`DISTURBANCE_STATES` (``()`` for none).
    """
    chans = tuple(channels) if channels is not None else tuple(c for c in MEASUREMENT_CHANNELS if c != "n_t_krpm")
    bad = [c for c in chans if c not in MEASUREMENT_CHANNELS]
    if bad or not chans:
        raise ConfigurationError(f"estimation channels: expected a non-empty subset of {list(MEASUREMENT_CHANNELS)}, got {list(chans)}")
    dist = tuple(disturbances)
    badd = [s for s in dist if s not in DISTURBANCE_STATES]
    if badd or len(set(dist)) != len(dist):
        raise ConfigurationError(f"disturbances: expected distinct names of {list(DISTURBANCE_STATES)}, got {list(dist)}")
    if len(dist) > len(chans):
        raise ConfigurationError(f"disturbances: at most as many as measured channels ({len(chans)}), got {len(dist)}")
    return _build(params, float(dt), chans, dist, bool(compile))


@functools.lru_cache(maxsize=8)
def _build(params, dt, chans, dist, compile) -> EstimationModel:
    import casadi as ca

    from ..control.airpath_model import build_airpath_model, ca_rename
    from ..engine.model import STATE_NAMES, casadi_ops, engine_rhs
    from ..engine.params import DEFAULT_PARAMS

    p = DEFAULT_PARAMS if params is None else params
    am = build_airpath_model(p, dt=dt, delays="states", jit=compile)
    f_ap, _ = am.model.to_casadi()
    nd_, ny = len(dist), len(chans)
    ne, nh = 8 + nd_, am.nx - 8
    nom = np.concatenate([_STATE_NOM, [DISTURBANCE_STATES[s] for s in dist]])
    xi, hs = ca.SX.sym("xi", ne), ca.SX.sym("h", nh)
    u, d = ca.SX.sym("u", 2), ca.SX.sym("d", 2)
    z = xi * ca.DM(nom)
    xnext = f_ap(ca.vertcat(z[:8], hs), u, d)
    x8n = xnext[:8]
    for j, s in enumerate(dist):
        i = STATE_NAMES.index(s)
        x8n[i] = x8n[i] + dt * z[8 + j]
    zn = ca.vertcat(x8n, z[8:]) if nd_ else x8n
    xin = zn / ca.DM(nom)
    A = ca.jacobian(xin, xi)
    hn = xnext[8:]
    predict = ca.Function("lmpc_est_predict", [xi, hs, u, d], [xin, hn, ca.densify(A)])
    # measurement model (outputs of the state only; the fuel and speed enter the flows)
    ops = casadi_ops()
    _, out = engine_rhs(z[:8], ca.vertcat(d[1], 0.0, 20.0, d[0]), p, ops)
    y = ca.vertcat(*[out[MEASUREMENT_CHANNELS[c][0]] * MEASUREMENT_CHANNELS[c][1] for c in chans])
    C = ca.jacobian(y, xi)
    measure = ca.Function("lmpc_est_measure", [xi, d], [ca.densify(y), ca.densify(C)])
    # EKF prediction and update
    P, q = ca.SX.sym("P", ne, ne), ca.SX.sym("q", ne)
    xp, hp, Ap = predict(xi, hs, u, d)
    Pp = ca.mtimes([Ap, P, Ap.T]) + ca.diag(q)
    Pp = 0.5 * (Pp + Pp.T)
    yp, Cp = measure(xp, d)
    s = ca.diag(ca.mtimes([Cp, Pp, Cp.T]))
    ekf_predict = ca.Function("lmpc_ekf_predict", [xi, hs, P, u, d, q],
                              [xp, hp, ca.densify(Pp), yp, ca.densify(Cp), s, ca.densify(Ap)])
    # the same with a given (frozen) Jacobian: the values only, no AD of the RK4 steps
    Af = ca.SX.sym("A", ne, ne)
    xv, hv, _ = predict(xi, hs, u, d)
    predict_value = ca.Function("lmpc_est_predict_value", [xi, hs, u, d], [xv, hv])
    xpv, hpv = predict_value(xi, hs, u, d)
    Ppf = ca.mtimes([Af, P, Af.T]) + ca.diag(q)
    Ppf = 0.5 * (Ppf + Ppf.T)
    ypf, Cpf = measure(xpv, d)
    sf = ca.diag(ca.mtimes([Cpf, Ppf, Cpf.T]))
    ekf_predict_frozen = ca.Function("lmpc_ekf_predict_frozen", [xi, hs, P, u, d, q, Af],
                                     [xpv, hpv, ca.densify(Ppf), ypf, ca.densify(Cpf), sf])
    Pm, Cm_in = ca.SX.sym("Pm", ne, ne), ca.SX.sym("C", ny, ne)
    ym, ypred, mask, r = ca.SX.sym("y", ny), ca.SX.sym("yp", ny), ca.SX.sym("mask", ny), ca.SX.sym("r", ny)
    Cm = ca.mtimes(ca.diag(mask), Cm_in)
    nu_ = mask * (ym - ypred)
    Rm = ca.diag(mask * r + (1 - mask))
    S = ca.mtimes([Cm, Pm, Cm.T]) + Rm
    K = ca.solve(S, ca.mtimes(Cm, Pm)).T
    xu = xi + ca.mtimes(K, nu_)
    IKC = ca.DM.eye(ne) - ca.mtimes(K, Cm)
    Pu = ca.mtimes([IKC, Pm, IKC.T]) + ca.mtimes([K, ca.diag(mask * r), K.T])
    Pu = 0.5 * (Pu + Pu.T)
    ekf_update = ca.Function("lmpc_ekf_update", [xi, Pm, ym, ypred, Cm_in, mask, r], [xu, ca.densify(Pu)])
    funcs = {"predict": predict, "measure": measure, "ekf_predict": ekf_predict, "ekf_update": ekf_update,
             "ekf_predict_frozen": ekf_predict_frozen}
    symbolic = dict(funcs)
    compiled = False
    if compile and os.environ.get("LMPC_CODEGEN", "1") != "0" and shutil.which(os.environ.get("CC", "gcc")):
        from ..engine.plant import COMPILE_ERRORS, compile_casadi

        tag = f"{'_'.join(chans)}_{'_'.join(dist) or 'nodist'}_{int(round(dt * 1e4))}"
        h = hashlib.sha1(tag.encode()).hexdigest()[:8]
        src = [ca_rename(fn, f"{fn.name()}_{h}") for fn in funcs.values()]
        try:
            funcs = dict(zip(funcs, compile_casadi(src, "lmpc_estimation", "-O2")[0]))
            compiled = True
        except COMPILE_ERRORS:  # pragma: no cover - compiler problem: keep the CasADi VM functions
            pass
    return EstimationModel(airpath=am, channels=chans, disturbances=dist, nominal=nom, nh=nh, functions=funcs,
                           compiled=compiled, symbolic=symbolic)
