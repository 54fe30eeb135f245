"""The engine envelope that cycle denormalisation needs.

The :class:`Envelope` protocol, the default envelope (imported lazily) and the conversions between torque
and fuel through it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from ..errors import ConfigurationError, DimensionError

__all__ = ["Envelope", "EnvelopeNotAvailable", "default_envelope", "resolve_envelope", "envelope_eval",
           "torque_for_fuel", "fuel_targets"]


@runtime_checkable
class Envelope(Protocol):
    """What cycle denormalisation needs from the engine (implemented by ``lmpc.engine.envelope``).

    Attributes
    ----------
    n_idle, n_lo, n_pref, n_hi, n_95h : float
        Characteristic speeds [rpm] (PROVENANCE section 1.4 definitions).

    Methods take and return arrays (vectorised): ``max_torque(n_e)`` full-load torque [N·m],
    ``motoring_torque(n_e)`` motoring (drag) torque [N·m, negative], ``fuel_for_torque(n_e, torque)``
    injected fuel [mg/stroke] that gives ``torque`` at the calibrated airpath state (non-decreasing in
    torque).  An optional attribute ``n_max`` [rpm] bounds the power-curve search of the FTP test speed
    (default :data:`PLANT_N_MAX`).
    """

    n_idle: float
    n_lo: float
    n_pref: float
    n_hi: float
    n_95h: float

    def max_torque(self, n_e) -> np.ndarray:
        """Return the full-load torque [N·m] at ``n_e`` [rpm]."""
        ...

    def motoring_torque(self, n_e) -> np.ndarray:
        """Return the motoring (drag) torque [N·m, negative] at ``n_e`` [rpm]."""
        ...

    def fuel_for_torque(self, n_e, torque) -> np.ndarray:
        """Return the injected fuel [mg/stroke] that gives ``torque`` [N·m] at ``n_e`` [rpm]."""
        ...


_ENVELOPE_MEMBERS = ("n_idle", "n_lo", "n_pref", "n_hi", "n_95h", "max_torque", "motoring_torque",
                     "fuel_for_torque")


class EnvelopeNotAvailable(ConfigurationError):
    """The default engine envelope (``lmpc.engine.envelope``) does not exist (yet) in this install."""


def default_envelope() -> Envelope:
    """Return the default engine envelope, ``lmpc.engine.envelope.default_envelope()`` (lazy import).

    Raises
    ------
    EnvelopeNotAvailable
        If that module or function does not exist.
    """
    import importlib

    try:
        _envelope_module = importlib.import_module("lmpc.engine.envelope")
    except ModuleNotFoundError as exc:
        if exc.name not in ("lmpc.engine.envelope",):
            raise
        raise EnvelopeNotAvailable(
            "envelope not available: the default engine envelope lmpc.engine.envelope.default_envelope() "
            "does not exist in this install yet; pass envelope=<an object with n_idle, n_lo, n_pref, n_hi, "
            "n_95h, max_torque(n), motoring_torque(n), fuel_for_torque(n, M)> (see lmpc.cycles.Envelope)"
        ) from None
    factory = getattr(_envelope_module, "default_envelope", None)
    if factory is None:
        raise EnvelopeNotAvailable("envelope not available: lmpc.engine.envelope has no default_envelope()")
    return factory()


def resolve_envelope(envelope: Envelope | None) -> Envelope:
    """Return ``envelope`` (``None``: the default one), checked for the members of :class:`Envelope`."""
    env = default_envelope() if envelope is None else envelope
    missing = [m for m in _ENVELOPE_MEMBERS if not hasattr(env, m)]
    if missing:
        raise ConfigurationError(
            f"envelope of type {type(env).__name__} lacks {missing}; see lmpc.cycles.Envelope")
    return env


def envelope_eval(fn: Callable, *args) -> np.ndarray:
    """Return ``fn(*args)`` as a float array of the arguments' broadcast shape (an envelope function's value)."""
    arrays = [np.asarray(a, dtype=float) for a in args]
    shape = np.broadcast_shapes(*(a.shape for a in arrays))
    out = np.asarray(fn(*arrays), dtype=float)
    if out.shape != shape:
        try:
            out = np.broadcast_to(out, shape).copy()
        except ValueError:
            raise DimensionError(f"envelope function {getattr(fn, '__name__', fn)!r} returned shape "
                                 f"{out.shape} for inputs of shape {shape}") from None
    return out


def torque_for_fuel(envelope: Envelope, n_e, fuel_mg, *, iterations: int = 60) -> np.ndarray:
    """Invert ``envelope.fuel_for_torque`` by bisection on [motoring torque, max torque] (vectorised).

    Fuel above the full-load fuel gives the full-load torque, fuel below the fuel at the motoring torque
    gives the motoring torque.
    """
    n = np.asarray(n_e, dtype=float)
    f = np.asarray(fuel_mg, dtype=float)
    n, f = np.broadcast_arrays(n, f)
    lo = envelope_eval(envelope.motoring_torque, n)
    hi = envelope_eval(envelope.max_torque, n)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        above = envelope_eval(envelope.fuel_for_torque, n, mid) >= f
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid)
    return 0.5 * (lo + hi)


def fuel_targets(envelope: Envelope, n: np.ndarray, torque: np.ndarray, motoring: np.ndarray) -> np.ndarray:
    """Return the fuel target [mg/stroke] of the torque demand; 0 at motoring points (fuel cut-off)."""
    fired = ~motoring
    fuel = np.zeros_like(n)
    if np.any(fired):
        fuel[fired] = envelope_eval(envelope.fuel_for_torque, n[fired], torque[fired])
    return fuel
