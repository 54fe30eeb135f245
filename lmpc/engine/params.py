"""Parameters of the Wahlstrom-Eriksson diesel engine model (plant spec section 4).

All 69 fields of the ``parameterData.mat`` struct ``model`` of the LiU package ``TCDI_EGR_VGT``
(Wahlstrom & Eriksson 2011, LGPL-3.0), copied verbatim from ``../shared/specs/plant.md`` section 4, plus
three structural flags that are not in the parameter file:

* ``actuator_dynamics``: EGR and VGT actuator lags and transport delays (``control.u_egract`` and
  ``control.u_vgtact`` in the package; default on);
* ``thesis_cylinder_temperature``: the single-iteration cylinder temperature of the mpc_thesis
  re-implementation (one fixed-point step from ``x_r = 0``, ``T_1 = T_1_Init``; spec section 5.2);
* ``n_fixed_point``: number of unrolled fixed-point iterations of the cylinder-temperature loop
  (spec section 3.4.4) in the default (converged) variant.

Values are facts taken from the published model; cite Wahlstrom & Eriksson, Proc. IMechE Part D
225(7):960-986, 2011, doi:10.1177/0954407011398177.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from ..errors import ConfigurationError

#: names of the fields that come from ``parameterData.mat`` (69), in spec order
PARAMETER_FIELDS: tuple[str, ...] = (
    "c_pa", "c_va", "c_pe", "c_ve", "R_a", "R_e", "gamma_a", "gamma_e", "gamma_c", "T_amb", "p_amb",
    "V_im", "p_im_Init", "T_im", "V_em", "p_em_Init", "r_c", "V_d", "q_HV", "AFs", "n_cyl", "T_w",
    "d_pipe", "l_pipe", "n_pipe", "h_tot", "R_c", "c_psi2", "c_phi2", "c_wpsiVec", "c_wphiVec", "Q_c",
    "eta_cmax", "w_copt", "pi_copt", "c_pi", "c_volVec", "T_1_Init", "x_r_Init", "eta_sc", "x_cv",
    "eta_igch", "c_fricVec", "A_egrmax", "c_egr", "PI_egropt", "tau_degr", "tau_egr1", "tau_egr2",
    "K_egr", "uInit_egr", "A_vgtmax", "K_t", "c_f1", "c_f2", "c_vgt1", "c_vgt2", "tau_vgt", "tau_dvgt",
    "uInit_vgt", "R_t", "BSR_opt", "eta_tmmax", "c_mVec", "w_tlin", "c_mlin", "J_t", "omega_t_Init",
    "X_Oc",
)

#: fields that hold a vector (length) or a matrix (shape)
_VECTOR_SHAPES: dict[str, tuple[int, ...]] = {
    "c_wpsiVec": (3,), "c_wphiVec": (3,), "Q_c": (2, 2), "c_volVec": (3,), "c_fricVec": (3,),
    "c_egr": (3,), "c_mVec": (3,),
}

#: fields that must be strictly positive
_POSITIVE = (
    "c_pa", "c_va", "c_pe", "c_ve", "R_a", "R_e", "gamma_a", "gamma_e", "gamma_c", "T_amb", "p_amb",
    "V_im", "p_im_Init", "T_im", "V_em", "p_em_Init", "r_c", "V_d", "q_HV", "AFs", "n_cyl", "T_w",
    "d_pipe", "l_pipe", "n_pipe", "R_c", "eta_cmax", "T_1_Init", "eta_sc", "eta_igch", "A_egrmax",
    "tau_egr1", "tau_egr2", "A_vgtmax", "K_t", "c_vgt1", "tau_vgt", "R_t", "BSR_opt", "eta_tmmax",
    "J_t", "omega_t_Init", "X_Oc", "w_tlin",
)
_NONNEGATIVE = ("tau_degr", "tau_dvgt", "h_tot", "x_r_Init", "x_cv")


@dataclass(frozen=True)
class EngineParams:
    """Parameters and structural flags of the mean-value engine model.

    Every field of spec section 4 is an attribute with the same name and the unit used in the
    equations (SI, except ``n_e`` in rpm, ``u_delta`` in mg/stroke = mg per cylinder and cycle, actuator
    positions in %).
    Vector fields are tuples in MATLAB ``polyval`` order (highest power first); ``Q_c`` is a nested
    2x2 tuple.  Instances are immutable; use :meth:`replace` for variants::

        p = EngineParams().replace(actuator_dynamics=False, T_amb=290.0)

    Raises
    ------
    ConfigurationError
        If a field is non-finite, has the wrong shape, or violates its sign constraint.
    """

    c_pa: float = 1011.0
    c_va: float = 724.0
    c_pe: float = 1332.0
    c_ve: float = 1046.0
    R_a: float = 287.0
    R_e: float = 286.0
    gamma_a: float = 1.3964088397790055
    gamma_e: float = 1.2734225621414914
    gamma_c: float = 1.35
    T_amb: float = 298.4636219512196
    p_amb: float = 101111.34146341463
    V_im: float = 0.022
    p_im_Init: float = 101111.34146341463
    T_im: float = 300.6185731707316
    V_em: float = 0.02
    p_em_Init: float = 101111.34146341463
    r_c: float = 17.0
    V_d: float = 0.01274
    q_HV: float = 42.9e6
    AFs: float = 14.57
    n_cyl: float = 6.0
    T_w: float = 298.4636219512196
    d_pipe: float = 0.1
    l_pipe: float = 1.0
    n_pipe: float = 2.0
    h_tot: float = 96.27545984019156
    R_c: float = 0.04
    c_psi2: float = 0.0
    c_phi2: float = 0.0
    c_wpsiVec: tuple[float, float, float] = (1.0882051052898697e-08, -1.7319760359675625e-04,
                                             1.0286164756408622e+00)
    c_wphiVec: tuple[float, float, float] = (-1.4297782685109732e-08, -1.5498814145503597e-03,
                                             2.9646172151290827e+01)
    Q_c: tuple[tuple[float, float], tuple[float, float]] = ((3.091897768531849, -2.4823201383170015),
                                                            (-2.4823201383170015, 2.1478559620438133))
    eta_cmax: float = 0.7363607879724583
    w_copt: float = 0.27533757461959213
    pi_copt: float = 1.045517746825637
    c_pi: float = 0.2707594738764899
    c_volVec: tuple[float, float, float] = (-2.0816619843224996e-04, -3.4465158052700592e-03,
                                            1.1497021021059144e+00)
    T_1_Init: float = 300.64178823529403
    x_r_Init: float = 0.0
    eta_sc: float = 1.1015294624801442
    x_cv: float = 2.3370584441920436e-14
    eta_igch: float = 0.6893563004149508
    c_fricVec: tuple[float, float, float] = (0.9727227568984633, -0.6768830302567218, 0.5981891259721203)
    A_egrmax: float = 0.0004
    c_egr: tuple[float, float, float] = (-1.1104237992346e-04, 1.778061228607777e-02, 0.0)
    PI_egropt: float = 0.6500040483261396
    tau_degr: float = 0.065
    tau_egr1: float = 0.05
    tau_egr2: float = 0.13
    K_egr: float = 1.8
    uInit_egr: float = 0.0
    A_vgtmax: float = 0.00084557672626439
    K_t: float = 2.89019266110711
    c_f1: float = 1.9479627004385558
    c_f2: float = -0.7763118932867504
    c_vgt1: float = 126.87193572285548
    c_vgt2: float = 117.14474688230767
    tau_vgt: float = 0.025
    tau_dvgt: float = 0.04
    uInit_vgt: float = 0.0
    R_t: float = 0.04
    BSR_opt: float = 0.9755203161802092
    eta_tmmax: float = 0.818002726891074
    c_mVec: tuple[float, float, float] = (1.3563440681098633, 2769.2092015766916, 0.010000098744565608)
    w_tlin: float = 2796.9012935924584
    c_mlin: float = 1.4021470818125312
    J_t: float = 2.0e-04
    omega_t_Init: float = 5235.987755982988
    X_Oc: float = 0.2314
    # --- structural flags (not in parameterData.mat) ---
    actuator_dynamics: bool = True
    thesis_cylinder_temperature: bool = False
    n_fixed_point: int = 8

    def __post_init__(self) -> None:
        for name in PARAMETER_FIELDS:
            value = getattr(self, name)
            if name in _VECTOR_SHAPES:
                try:
                    arr = np.asarray(value, dtype=float)
                except (TypeError, ValueError) as exc:
                    raise ConfigurationError(f"EngineParams.{name}: expected numbers of shape "
                                             f"{_VECTOR_SHAPES[name]}, got {value!r}") from exc
                if arr.shape != _VECTOR_SHAPES[name]:
                    raise ConfigurationError(f"EngineParams.{name}: expected shape {_VECTOR_SHAPES[name]}, "
                                             f"got {arr.shape}")
                if not np.all(np.isfinite(arr)):
                    raise ConfigurationError(f"EngineParams.{name}: expected finite values, got {value!r}")
                tup = tuple(tuple(float(v) for v in row) for row in arr) if arr.ndim == 2 else \
                    tuple(float(v) for v in arr)
                object.__setattr__(self, name, tup)
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                    raise ConfigurationError(f"EngineParams.{name}: expected a real number, got {value!r}")
                value = float(value)
                if not math.isfinite(value):
                    raise ConfigurationError(f"EngineParams.{name}: expected a finite number, got {value!r}")
                if name in _POSITIVE and value <= 0.0:
                    raise ConfigurationError(f"EngineParams.{name}: expected > 0, got {value!r}")
                if name in _NONNEGATIVE and value < 0.0:
                    raise ConfigurationError(f"EngineParams.{name}: expected >= 0, got {value!r}")
                object.__setattr__(self, name, value)
        if not 0.0 < self.PI_egropt < 1.0:
            raise ConfigurationError(f"EngineParams.PI_egropt: expected in (0, 1), got {self.PI_egropt!r}")
        if not 0.0 < self.X_Oc <= 1.0:
            raise ConfigurationError(f"EngineParams.X_Oc: expected in (0, 1], got {self.X_Oc!r}")
        if self.w_tlin <= self.c_mVec[1]:
            raise ConfigurationError(f"EngineParams.w_tlin: expected > c_mVec[1] = {self.c_mVec[1]!r}, "
                                     f"got {self.w_tlin!r}")
        for flag in ("actuator_dynamics", "thesis_cylinder_temperature"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise ConfigurationError(f"EngineParams.{flag}: expected a bool, got {getattr(self, flag)!r}")
            object.__setattr__(self, flag, bool(getattr(self, flag)))
        n = self.n_fixed_point
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= int(n) <= 200:
            raise ConfigurationError(f"EngineParams.n_fixed_point: expected an integer in [1, 200], got {n!r}")
        object.__setattr__(self, "n_fixed_point", int(n))

    # ------------------------------------------------------------------ helpers
    def replace(self, **overrides: Any) -> EngineParams:
        """Return a copy with some fields replaced (unknown names raise :class:`ConfigurationError`)."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigurationError(f"EngineParams.replace: unknown field(s) {unknown}; expected names "
                                     f"from spec section 4 or a flag")
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        """All fields (parameters and flags) as a plain dict (JSON-serialisable)."""
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @property
    def flags(self) -> tuple[bool, bool, int]:
        """The structural flags ``(actuator_dynamics, thesis_cylinder_temperature, n_fixed_point)``."""
        return (self.actuator_dynamics, self.thesis_cylinder_temperature, self.n_fixed_point)

    def vector(self) -> np.ndarray:
        """Return the numeric parameters flattened in :data:`PARAMETER_FIELDS` order (vectors row-major).

        This is the value of the parameter input ``P`` of the CasADi functions of
        :mod:`lmpc.engine.model`; its length is :func:`parameter_vector_length`.
        """
        out: list[float] = []
        for name in PARAMETER_FIELDS:
            v = getattr(self, name)
            if name in _VECTOR_SHAPES:
                out.extend(np.asarray(v, dtype=float).ravel().tolist())
            else:
                out.append(v)
        return np.asarray(out, dtype=float)


def parameter_vector_length() -> int:
    """Length of :meth:`EngineParams.vector` (69 fields, vectors expanded)."""
    return sum(int(np.prod(_VECTOR_SHAPES.get(n, (1,)))) for n in PARAMETER_FIELDS)


def unflatten(vec, template: EngineParams) -> dict[str, Any]:
    """Split a flat parameter vector (numbers or CasADi symbols) back into named fields.

    Vector fields become tuples (``Q_c`` a 2x2 nested tuple); the elements keep their type, so the
    same function turns a CasADi ``SX`` vector into symbolic parameters.
    """
    out: dict[str, Any] = {}
    i = 0
    for name in PARAMETER_FIELDS:
        shape = _VECTOR_SHAPES.get(name)
        if shape is None:
            out[name] = vec[i]
            i += 1
        elif len(shape) == 1:
            out[name] = tuple(vec[i + j] for j in range(shape[0]))
            i += shape[0]
        else:
            out[name] = tuple(tuple(vec[i + r * shape[1] + c] for c in range(shape[1])) for r in range(shape[0]))
            i += shape[0] * shape[1]
    for flag in ("actuator_dynamics", "thesis_cylinder_temperature", "n_fixed_point"):
        out[flag] = getattr(template, flag)
    return out


DEFAULT_PARAMS = EngineParams()
