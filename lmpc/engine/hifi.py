r"""The high-fidelity plant: the engine model with a selectable emission head (paper: GT-Power + FNN).

The paper co-simulates its GT-Power airpath model with the FNN emission model; lmpc's stand-in is the
Wahlstrom-Eriksson plant (:class:`lmpc.engine.plant.EnginePlant`) with an emission head evaluated on the
plant outputs:

* ``"em1"`` (default) -- the ASSUMED EM-1 correlations (:class:`lmpc.engine.emissions.EM1`), the "truth"
  of the generated dynamometer data;
* an FNN -- any object with ``predict(V) -> (N, 2)`` on the paper's 10 inputs (``lmpc.nn.FNN``, NumPy
  inference, no torch).  ``lmpc.engine`` imports no network code: the head object is passed in.

The 10 FNN inputs come from the plant outputs and the fuel-path maps (:func:`fnn_input_matrix`,
plant spec section 8):

====================  ==========================================================  ================
input                 plant signal                                                unit
====================  ==========================================================  ================
``p_rail_bar``        rail-pressure map at (n_e, u_delta) plus the FuelPath offset  bar
``soi_deg``           SOI map plus offset                                          deg CA ATDC
``u_delta_mg``        u_delta                                                      mg/stroke
``torque_nm``         M_e                                                          N m
``speed_rpm``         n_e                                                          rpm
``p_im_kpa``          p_im / 1000                                                  kPa
``p_em_kpa``          p_em / 1000                                                  kPa
``maf_kgh``           3600 W_c                                                     kg/h
``egr_pos_pct``       u_egr_act (EGR actuator output, 0 = closed)                  %
``vgt_pos_pct``       u_vgt_act (VGT actuator output, 100 = open)                  %
====================  ==========================================================  ================

Example
-------
>>> from lmpc.nn import load_fnn                                        # doctest: +SKIP
>>> hp = HighFidelityPlant(emission_head=load_fnn("lmpc/resources/models/fnn"))        # doctest: +SKIP
>>> hp.reset(u0=(110.0, 40.0, 60.0, 1500.0), steady=True)               # doctest: +SKIP
>>> hp.step(110.0, 40.0, 60.0, 1500.0, n_steps=20); hp.emissions()      # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..errors import ConfigurationError, DimensionError
from .emissions import EM1
from .fuelpath import FuelPath

__all__ = ["FNN_INPUT_NAMES", "HighFidelityPlant", "fnn_input_matrix", "evaluate_head", "head_name"]

#: the paper's 10 FNN inputs, in network order (equal to ``lmpc.data.schema.FNN_INPUTS``)
FNN_INPUT_NAMES: tuple[str, ...] = ("p_rail_bar", "soi_deg", "u_delta_mg", "torque_nm", "speed_rpm",
                                    "p_im_kpa", "p_em_kpa", "maf_kgh", "egr_pos_pct", "vgt_pos_pct")
#: plant outputs needed to build the FNN inputs
_PLANT_SIGNALS = ("u_delta", "M_e", "n_e", "p_im", "p_em", "W_c", "u_egr_act", "u_vgt_act")


def _sig(signals: Mapping[str, Any], name: str) -> np.ndarray:
    try:
        return np.asarray(signals[name], dtype=float)
    except KeyError:
        raise ConfigurationError(f"plant signals: missing {name!r} (needed for the FNN inputs "
                                 f"{list(_PLANT_SIGNALS)}); got {sorted(signals)}") from None


def fnn_input_matrix(signals: Mapping[str, Any], fuel_path: FuelPath | None = None) -> np.ndarray:
    """Return the paper's 10 FNN inputs from plant signals (scalars or arrays of shape ``(T,)``).

    Parameters
    ----------
    signals : mapping
        Plant outputs (names of :data:`lmpc.engine.model.OUTPUT_NAMES`, SI units): at least
        ``u_delta, M_e, n_e, p_im, p_em, W_c, u_egr_act, u_vgt_act``.  ``p_rail_bar`` / ``soi_deg``,
        if present, override the fuel-path maps.
    fuel_path : FuelPath, optional
        Fuel-path maps with offsets (default: on the maps).

    Returns
    -------
    numpy.ndarray, shape (T, 10)
        Columns in :data:`FNN_INPUT_NAMES` order.  The actuator positions are clipped to [0, 100] %
        (a position sensor reads the end stop, not the small overshoot of the second-order actuator).
    """
    fp = fuel_path if fuel_path is not None else FuelPath()
    u = _sig(signals, "u_delta")
    n = _sig(signals, "n_e")
    p_rail, soi = fp(n, u)
    if "p_rail_bar" in signals:
        p_rail = np.asarray(signals["p_rail_bar"], dtype=float)
    if "soi_deg" in signals:
        soi = np.asarray(signals["soi_deg"], dtype=float)
    cols = [p_rail, soi, u, _sig(signals, "M_e"), n, _sig(signals, "p_im") / 1e3, _sig(signals, "p_em") / 1e3,
            _sig(signals, "W_c") * 3600.0, np.clip(_sig(signals, "u_egr_act"), 0.0, 100.0),
            np.clip(_sig(signals, "u_vgt_act"), 0.0, 100.0)]
    try:
        cols = list(np.broadcast_arrays(*cols))
    except ValueError as exc:
        raise DimensionError(f"plant signals do not broadcast: {exc}") from None
    return np.stack([np.atleast_1d(c) for c in cols], axis=-1).astype(float)


def head_name(head: Any) -> str:
    """Short description of an emission head (``"EM-1"`` or ``"FNN(...)"``)."""
    if isinstance(head, EM1):
        return "EM-1"
    return repr(head)


def _is_fnn(head: Any) -> bool:
    return hasattr(head, "predict") and not isinstance(head, EM1)


def evaluate_head(head: Any, signals: Mapping[str, Any], fuel_path: FuelPath | None = None) -> dict[str, np.ndarray]:
    """Evaluate an emission head on plant signals; returns ``{"nox_ppm", "soot_pct"}`` arrays ``(T,)``.

    An FNN-like head (``predict``) gets :func:`fnn_input_matrix`; if it declares ``input_names`` they
    must be :data:`FNN_INPUT_NAMES`.  Any other head is called as ``head(signals)`` (EM-1's interface)
    with ``p_rail_bar``/``soi_deg`` from the fuel path added.
    """
    fp = fuel_path if fuel_path is not None else FuelPath()
    if _is_fnn(head):
        names = tuple(getattr(head, "input_names", FNN_INPUT_NAMES))
        if names != FNN_INPUT_NAMES:
            raise ConfigurationError(f"emission head inputs: expected {list(FNN_INPUT_NAMES)}, got {list(names)}")
        Y = np.asarray(head.predict(fnn_input_matrix(signals, fp)), dtype=float)
        if Y.ndim != 2 or Y.shape[1] != 2:
            raise DimensionError(f"emission head predict: expected shape (T, 2) [nox_ppm, soot_pct], got {Y.shape}")
        return {"nox_ppm": Y[:, 0].copy(), "soot_pct": Y[:, 1].copy()}
    sig = dict(signals)
    n = _sig(signals, "n_e")
    u = _sig(signals, "u_delta")
    p_rail, soi = fp(n, u)
    sig.setdefault("p_rail_bar", p_rail)
    sig.setdefault("soi_deg", soi)
    out = head(sig)
    return {"nox_ppm": np.atleast_1d(np.asarray(out["nox_ppm"], dtype=float)),
            "soot_pct": np.atleast_1d(np.asarray(out["soot_pct"], dtype=float))}


class HighFidelityPlant:
    r"""The engine plant with an emission head: the paper's "GT-Power + FNN" co-simulation model.

    .. math::

        x_{i+1} = \mathrm{RK4}(x_i, u_i),\qquad
        [\mathrm{NOx}, \mathrm{soot}]_i = h_{em}\big(v(x_i, u_i)\big)

    with :math:`v` the 10 FNN inputs of :func:`fnn_input_matrix` (FNN head) or the EM-1 signals.

    Parameters
    ----------
    emission_head : {"em1", "fnn"} or object, optional
        ``None`` / ``"em1"``: EM-1 (ASSUMED "truth"); an object with ``predict`` (e.g. ``lmpc.nn.FNN``);
        or any callable with EM-1's interface.
    params : EngineParams, optional
        Plant parameters.
    dt : float
        Plant step [s] (default 5 ms).
    fuel_path : FuelPath, optional
        Rail-pressure / SOI maps and offsets (default: on the maps).
    codegen : bool, optional
        Passed to :class:`~lmpc.engine.plant.EnginePlant`.
    """

    def __init__(self, emission_head: Any = None, *, params=None, dt: float = 0.005,
                 fuel_path: FuelPath | None = None, codegen: bool | None = None) -> None:
        from .plant import EnginePlant

        if emission_head is None or (isinstance(emission_head, str) and emission_head.lower() in ("em1", "em-1")):
            emission_head = EM1()
        elif isinstance(emission_head, str):
            raise ConfigurationError(f"emission_head: expected 'em1' or a head object (e.g. lmpc.nn.FNN), "
                                     f"got {emission_head!r}")
        elif not (_is_fnn(emission_head) or callable(emission_head)):
            raise ConfigurationError(f"emission_head: expected an object with predict(V) or a callable, got "
                                     f"{type(emission_head).__name__}")
        self.head = emission_head
        self.fuel_path = fuel_path if fuel_path is not None else FuelPath()
        self.plant = EnginePlant(params, dt=dt, codegen=codegen)
        from .model import OUTPUT_NAMES

        self._names = OUTPUT_NAMES

    def __repr__(self) -> str:
        return f"HighFidelityPlant(emission_head={head_name(self.head)}, dt={self.dt})"

    # ---------------------------------------------------------------- plant interface
    @property
    def dt(self) -> float:
        """Sample time of the wrapped plant [s]."""
        return self.plant.dt

    @property
    def t(self) -> float:
        """Current time of the wrapped plant [s]."""
        return self.plant.t

    @property
    def x(self) -> np.ndarray:
        """Current state of the wrapped plant (a copy, :data:`~lmpc.engine.plant.STATE_NAMES` order)."""
        return self.plant.x

    def reset(self, x0: Sequence[float] | np.ndarray | None = None, *, u0: Sequence[float] | None = None,
              steady: bool = False) -> np.ndarray:
        """Reset the plant (see :meth:`lmpc.engine.plant.EnginePlant.reset`)."""
        return self.plant.reset(x0, u0=u0, steady=steady)

    def step(self, u_delta: float, u_egr: float, u_vgt: float, n_e: float, n_steps: int = 1) -> np.ndarray:
        """Advance ``n_steps`` plant steps with held commands (see :meth:`EnginePlant.step`)."""
        return self.plant.step(u_delta, u_egr, u_vgt, n_e, n_steps)

    def outputs(self) -> dict[str, float]:
        """Plant outputs at the current time (see :meth:`EnginePlant.outputs`)."""
        return self.plant.outputs()

    def output_vector(self) -> np.ndarray:
        """Plant outputs as a vector in :data:`lmpc.engine.model.OUTPUT_NAMES` order."""
        return self.plant.output_vector()

    # ---------------------------------------------------------------- emissions
    def fnn_inputs(self) -> np.ndarray:
        """Return the 10 FNN inputs at the current time, shape ``(10,)``."""
        return fnn_input_matrix(self.outputs(), self.fuel_path)[0]

    def emissions(self) -> dict[str, float]:
        """``{"nox_ppm", "soot_pct"}`` of the emission head at the current time."""
        e = evaluate_head(self.head, self.outputs(), self.fuel_path)
        return {k: float(v[0]) for k, v in e.items()}

    def emissions_batch(self, trace: Mapping[str, Any] | np.ndarray) -> dict[str, np.ndarray]:
        """Emissions over a logged trace.

        Parameters
        ----------
        trace : mapping name -> (T,) array of plant outputs, or an array ``(T, NY)`` of output vectors
            (rows of :meth:`output_vector`).
        """
        if isinstance(trace, np.ndarray):
            Y = np.atleast_2d(trace)
            if Y.shape[1] != len(self._names):
                raise DimensionError(f"trace: expected shape (T, {len(self._names)}) output vectors, got {Y.shape}")
            trace = {n: Y[:, i] for i, n in enumerate(self._names)}
        return evaluate_head(self.head, trace, self.fuel_path)
