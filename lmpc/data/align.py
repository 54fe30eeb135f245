r"""Time alignment of analyser channels to the engine signals (dynamometer post-processing).

An emission analyser reports the engine-out concentration late and smoothed: a transport delay
:math:`d` (sample line, analyser dead time) and a first-order response :math:`\tau`,

.. math:: \tau\,\dot y(t) + y(t) = u(t - d),

(:class:`lmpc.engine.emissions.SensorChannel`).  A static emission model (the FNN) maps the engine signals at
time :math:`t` to the emissions at :math:`t`, so its training targets must be aligned first, as a test-bed
pipeline does.  :func:`align_channel` does both steps:

1. **dead-time shift**: :math:`\tilde y_k = y_{k + d/h}` (the last ``d/h`` samples repeat the last value);
2. **response compensation** (inverse of the first-order lag): :math:`\hat u = \bar y + \tau\,\dot{\bar y}`,
   with :math:`\bar y` and :math:`\dot{\bar y}` from a Savitzky-Golay filter (window ``window`` samples,
   polynomial ``polyorder``, centred, so no phase shift).  The smoothing bounds the noise gain of the
   differentiation; the result is clipped to ``[0, max_value]`` (a concentration, an opacity <= 100 %).

:data:`DEFAULT_ALIGNMENT` holds the window per channel chosen on the generated transient set (seed 0,
10 Hz, noise of :class:`lmpc.data.generate.NoiseModel`) by the MAE of the aligned signal against the true
engine-out emission (not available for real data; for a real analyser use its measured :math:`d`,
:math:`\tau`): NOx 20.1 ppm raw, 16.0 ppm after the shift only, 4.7 ppm aligned (window 11 = 1.1 s,
order 2); soot 0.99 % raw, 0.45 % shifted, 0.13 % aligned (window 7, order 2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigurationError, DataError

__all__ = ["Alignment", "DEFAULT_ALIGNMENT", "align_channel", "align_emissions"]


@dataclass(frozen=True)
class Alignment:
    """How one analyser channel is aligned: its delay and time constant [s] and the smoothing filter."""

    delay_s: float
    tau_s: float
    window: int = 11
    polyorder: int = 2
    #: physical upper bound of the channel (the compensation may overshoot a saturated reading)
    max_value: float = math.inf

    def validate(self) -> None:
        """Check the settings; raise :class:`~lmpc.errors.ConfigurationError` naming the bad field."""
        for name in ("delay_s", "tau_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigurationError(f"Alignment.{name}: expected a finite number >= 0 s, got {v!r}")
        if int(self.window) < 3 or int(self.window) % 2 == 0:
            raise ConfigurationError(f"Alignment.window: expected an odd number of samples >= 3, got {self.window!r}")
        if not 0 <= int(self.polyorder) < int(self.window):
            raise ConfigurationError(f"Alignment.polyorder: expected 0 <= polyorder < window ({self.window}), "
                                     f"got {self.polyorder!r}")

    def to_dict(self) -> dict:
        """Return the settings as a plain dict."""
        return asdict(self)


def _defaults() -> dict[str, Alignment]:
    from ..engine.emissions import NOX_SENSOR, OPACIMETER

    return {"nox_ppm": Alignment(NOX_SENSOR.delay_s, NOX_SENSOR.tau_s, 11, 2, 5000.0),
            "soot_pct": Alignment(OPACIMETER.delay_s, OPACIMETER.tau_s, 7, 2, 100.0)}


#: alignment of the generated analyser channels (the ASSUMED sensors of :mod:`lmpc.engine.emissions`)
DEFAULT_ALIGNMENT: dict[str, Alignment] = _defaults()


def align_channel(y, dt: float, alignment: Alignment) -> np.ndarray:
    """Align one analyser signal sampled every ``dt`` seconds (see the module docstring).

    Raises :class:`~lmpc.errors.DataError` for a non-finite sample and
    :class:`~lmpc.errors.ConfigurationError` when the delay is not a whole number of samples.
    """
    from scipy.signal import savgol_filter

    alignment.validate()
    y = np.asarray(y, dtype=float)
    if y.ndim != 1:
        raise DataError(f"align_channel: expected a 1-D signal, got shape {y.shape}")
    if not np.all(np.isfinite(y)):
        raise DataError("align_channel: the signal has NaN or inf samples")
    if not (np.isfinite(dt) and dt > 0):
        raise ConfigurationError(f"align_channel: dt must be > 0 s, got {dt!r}")
    d = alignment.delay_s / dt
    if abs(d - round(d)) > 1e-6:
        raise ConfigurationError(f"align_channel: delay {alignment.delay_s} s is not a multiple of dt = {dt} s")
    d = int(round(d))
    if y.size == 0:
        return y.copy()
    shifted = np.concatenate([y[d:], np.full(min(d, y.size), y[-1])]) if d else y.copy()
    w = int(alignment.window)
    if alignment.tau_s == 0.0 or y.size < w:
        return np.clip(shifted, 0.0, alignment.max_value)
    smooth = savgol_filter(shifted, w, int(alignment.polyorder), mode="interp")
    slope = savgol_filter(shifted, w, int(alignment.polyorder), deriv=1, delta=dt, mode="interp")
    return np.clip(smooth + alignment.tau_s * slope, 0.0, alignment.max_value)


def align_emissions(df, dt: float, alignment: Mapping[str, Alignment] | None = None, *,
                    keep_raw_suffix: str | None = "_analyser"):
    """Align the analyser columns of a transient table in place, one segment at a time.

    ``alignment`` maps column names to :class:`Alignment` (default :data:`DEFAULT_ALIGNMENT`); columns not in
    the table are skipped.  With ``keep_raw_suffix`` the unaligned values are kept as ``<column><suffix>``.
    Returns ``df``.
    """
    from .schema import segments

    al = dict(DEFAULT_ALIGNMENT if alignment is None else alignment)
    seg = np.asarray(segments(df))
    for col, a in al.items():
        if col not in df.columns:
            continue
        raw = df[col].to_numpy(dtype=float)
        out = raw.copy()
        for s in dict.fromkeys(seg.tolist()):
            m = seg == s
            out[m] = align_channel(raw[m], dt, a)
        if keep_raw_suffix:
            df[col + keep_raw_suffix] = raw
        df[col] = out
    return df
